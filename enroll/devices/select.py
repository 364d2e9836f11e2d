"""Choose and build a rig from the user's options. The only place that knows the backends."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from enroll.devices.base import Rig
from enroll.errors import DeviceNotFoundError, InvalidInputError, MissingExtraError

log = logging.getLogger(__name__)

Backend = Literal["auto", "real", "mock"]
# The simulated camera's image size: below this nothing is recognisable, above it a frame no
# longer fits comfortably in memory.
MIN_IMAGE_SIDE = 32
MAX_IMAGE_SIDE = 8192
# The simulated camera's distance, within the SR300's depth range (0.2-1.5 m): nearest a
# little beyond 0.2 m, as an object's near side stands nearer than the point looked at
MIN_CAMERA_DISTANCE_M = 0.25
MAX_CAMERA_DISTANCE_M = 1.5


@dataclass(frozen=True)
class RigOptions:
    """Which rig to drive: the real one (RealSense + Dynamixel) or the simulator."""

    backend: Backend = "auto"
    """auto: the real rig if a RealSense is connected; real: RealSense + Dynamixel; mock: the simulator."""
    serial: str | None = None
    """Real rig: serial number of the RealSense to use (default: the first one found)."""
    playback: Path | None = None
    """Real rig: replay a librealsense recording (.db3, or .bag from older SDKs) instead of a live camera."""
    port: str = "/dev/ttyUSB0"
    """Real rig: serial port of the Dynamixel turntable."""
    baudrate: int = 57600
    """Real rig: the servo's baud rate."""
    servo_id: int = 1
    """Real rig: the servo's Dynamixel id."""
    gear_ratio: float = 1.0
    """Real rig: motor turns per plate turn."""
    rehome: bool = False
    """Real rig: the plate stands at its zero mark; take it as angle 0 (needed after the servo lost power, at a gear ratio other than 1)."""
    depth_median: int = 1
    """Real rig: median over this many depth frames per view (fewer holes, slower)."""
    laser_power: float | None = None
    """Real rig: projector power (SR300 0-16, D400 0-360 mW; checked against the camera's range); default: the camera's own."""
    accuracy: float | None = None
    """Real rig, SR300: patterns per frame, 1-3 (more: finer depth, lower depth frame rate)."""
    motion_range: float | None = None
    """Real rig, SR300: motion vs range trade-off, 0-220 (higher: longer range, worse with motion)."""
    filter_option: float | None = None
    """Real rig, SR300: which of the firmware's depth filters runs, 0-7."""
    confidence_threshold: float | None = None
    """Real rig, SR300: a pixel below this confidence (0-15) gets no depth."""
    lock_exposure: bool = True
    """Real rig: lock colour auto-exposure and white balance after warm-up, so the background and the views match."""
    model: Path | None = None
    """Mock rig: a textured OBJ/PLY/GLB to simulate instead of the built-in demo object."""
    seed: int = 0
    """Mock rig: the simulation's seed (the same seed gives the same rig and images)."""
    width: int = 640
    """Mock rig: image width in pixels."""
    height: int = 480
    """Mock rig: image height in pixels."""
    camera_distance: float | None = None
    """Mock rig: metres from the camera to the point on the turntable's axis it looks at (default 0.55, where the demo objects fit; nearer for an object a few cm across). Calibrate again after changing it."""

    def __post_init__(self) -> None:
        # Checked here, before any device or renderer sees them, so a typo is one line.
        if not (MIN_IMAGE_SIDE <= self.width <= MAX_IMAGE_SIDE) or not (
            MIN_IMAGE_SIDE <= self.height <= MAX_IMAGE_SIDE
        ):
            raise InvalidInputError(
                f"--width and --height must be between {MIN_IMAGE_SIDE} and {MAX_IMAGE_SIDE} "
                f"pixels, got {self.width}x{self.height}"
            )
        if self.baudrate <= 0:
            raise InvalidInputError(f"--baudrate must be positive, got {self.baudrate}")
        if not 0 <= self.servo_id <= 252:  # 253 and up are reserved or broadcast (Protocol 2.0)
            raise InvalidInputError(f"--servo-id must be between 0 and 252, got {self.servo_id}")
        if not self.gear_ratio > 0:
            raise InvalidInputError(f"--gear-ratio must be positive, got {self.gear_ratio}")
        if self.camera_distance is not None and not (
            MIN_CAMERA_DISTANCE_M <= self.camera_distance <= MAX_CAMERA_DISTANCE_M
        ):
            raise InvalidInputError(
                f"--camera-distance must be between {MIN_CAMERA_DISTANCE_M} and "
                f"{MAX_CAMERA_DISTANCE_M} m (the SR300 measures depth from 0.2 to 1.5 m), "
                f"got {self.camera_distance}"
            )
        if self.depth_median < 1:
            raise InvalidInputError(f"--depth-median must be at least 1, got {self.depth_median}")


def _real_rig(opts: RigOptions, ask: Callable[[str], None]) -> Rig:
    from enroll.devices.dynamixel import DynamixelConfig, DynamixelTurntable
    from enroll.devices.human import HumanStage
    from enroll.devices.realsense import RealSenseCamera, RealSenseConfig

    camera = RealSenseCamera(
        RealSenseConfig(
            serial=opts.serial,
            playback=opts.playback,
            depth_median=opts.depth_median,
            laser_power=opts.laser_power,
            accuracy=opts.accuracy,
            motion_range=opts.motion_range,
            filter_option=opts.filter_option,
            confidence_threshold=opts.confidence_threshold,
            lock_exposure=opts.lock_exposure,
        )
    )
    turntable = DynamixelTurntable(
        DynamixelConfig(
            port=opts.port,
            baudrate=opts.baudrate,
            servo_id=opts.servo_id,
            gear_ratio=opts.gear_ratio,
            rehome=opts.rehome,
        )
    )
    return Rig(camera, turntable, HumanStage(ask))


def _mock_rig(opts: RigOptions, object_name: str) -> Rig:
    from enroll.devices.base import Intrinsics
    from enroll.devices.mock import MockRigConfig, make_mock_rig

    # The SR300's colour lens keeps its vertical field of view across modes (4:3 and 16:9 crops).
    base = MockRigConfig().intrinsics
    f = base.fy * opts.height / base.height
    intr = Intrinsics(opts.width, opts.height, f, f, (opts.width - 1) / 2, (opts.height - 1) / 2)
    placed = {} if opts.camera_distance is None else {"camera_distance_m": opts.camera_distance}
    return make_mock_rig(
        MockRigConfig(
            object=object_name, model=opts.model, seed=opts.seed, intrinsics=intr, **placed
        )
    )


def real_rig_present() -> bool:
    """True when a RealSense camera is connected (and its SDK installed)."""
    try:
        from enroll.devices.realsense import find_cameras

        return bool(find_cameras())
    except MissingExtraError:
        return False


def make_rig(opts: RigOptions, ask: Callable[[str], None], object_name: str = "epsom_salts") -> Rig:
    """Build (not connect) the rig. `ask` is how a real rig's stage asks the person for help;
    `object_name` is the demo object the mock rig simulates when `opts.model` is not given."""
    if opts.backend == "mock":
        return _mock_rig(opts, object_name)
    if opts.backend == "auto" and opts.playback is None and not real_rig_present():
        raise DeviceNotFoundError(
            "no RealSense camera found (is it plugged in, and is pyrealsense2 installed?); "
            "to try enroll without hardware use --backend mock"
        )
    return _real_rig(opts, ask)
