"""Choose and build a rig from the user's options. The only place that knows the backends."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from enroll.devices.base import Rig
from enroll.errors import DeviceNotFoundError, MissingExtraError

log = logging.getLogger(__name__)

Backend = Literal["auto", "real", "mock"]


@dataclass(frozen=True)
class RigOptions:
    """How to reach the rig.

    backend: "mock" is the simulator; "real" a RealSense camera and a Dynamixel turntable;
    "auto" the real rig when a camera is found, else an error suggesting --backend mock.
    """

    backend: Backend = "auto"
    # real rig
    serial: str | None = None
    playback: Path | None = None
    port: str = "/dev/ttyUSB0"
    baudrate: int = 57600
    servo_id: int = 1
    gear_ratio: float = 1.0
    depth_median: int = 1
    # mock rig
    object: str = "epsom_salts"
    model: Path | None = None
    seed: int = 0
    width: int = 640
    height: int = 480


def _real_rig(opts: RigOptions, ask: Callable[[str], None]) -> Rig:
    from enroll.devices.dynamixel import DynamixelConfig, DynamixelTurntable
    from enroll.devices.human import HumanStage
    from enroll.devices.realsense import RealSenseCamera, RealSenseConfig

    camera = RealSenseCamera(
        RealSenseConfig(serial=opts.serial, playback=opts.playback, depth_median=opts.depth_median)
    )
    turntable = DynamixelTurntable(
        DynamixelConfig(
            port=opts.port, baudrate=opts.baudrate, servo_id=opts.servo_id, gear_ratio=opts.gear_ratio
        )
    )
    return Rig(camera, turntable, HumanStage(ask))


def _mock_rig(opts: RigOptions) -> Rig:
    from enroll.devices.base import Intrinsics
    from enroll.devices.mock import MockRigConfig, make_mock_rig

    # The SR300's colour lens keeps its vertical field of view across modes (4:3 and 16:9 crops).
    base = MockRigConfig().intrinsics
    f = base.fy * opts.height / base.height
    intr = Intrinsics(opts.width, opts.height, f, f, (opts.width - 1) / 2, (opts.height - 1) / 2)
    return make_mock_rig(
        MockRigConfig(object=opts.object, model=opts.model, seed=opts.seed, intrinsics=intr)
    )


def real_rig_present() -> bool:
    """True when a RealSense camera is connected (and its SDK installed)."""
    try:
        from enroll.devices.realsense import find_cameras

        return bool(find_cameras())
    except MissingExtraError:
        return False


def make_rig(opts: RigOptions, ask: Callable[[str], None]) -> Rig:
    """Build (not connect) the rig. `ask` is how a real rig's stage asks the person for help."""
    if opts.backend == "mock":
        return _mock_rig(opts)
    if opts.backend == "auto" and opts.playback is None and not real_rig_present():
        raise DeviceNotFoundError(
            "no RealSense camera found (is it plugged in, and is pyrealsense2 installed?); "
            "to try enroll without hardware use --backend mock"
        )
    return _real_rig(opts, ask)
