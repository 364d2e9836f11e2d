"""`enroll capture` as one library call: build the rig, check its calibration, capture, fuse clouds."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from enroll.capture.capture import (
    CaptureConfig,
    CaptureProgress,
    CaptureResult,
    capture_object,
    plan_sequences,
)
from enroll.dataset import ObjectDir
from enroll.devices.base import Camera, Intrinsics
from enroll.devices.select import RigOptions, make_rig

log = logging.getLogger(__name__)


def _rig_calibration(
    root: Path, opts: RigOptions, camera: Camera, intrinsics: Intrinsics
) -> tuple[tuple[float, ...], ...] | None:
    """T_cam_table from <root>/rig.json, checked against this camera; None on an uncalibrated mock."""
    from enroll.calib import load_rig, rig_path  # calibration pulls in cv2.aruco; only needed here

    if not rig_path(root).exists() and opts.backend == "mock":
        log.warning(
            "no rig.json: capturing without T_cam_table (`enroll calibrate --backend mock`)"
        )
        return None
    return load_rig(root, camera.describe(), intrinsics).T_cam_table


def run_capture(
    opts: RigOptions,
    config: CaptureConfig,
    ask: Callable[[str], None],
    progress: CaptureProgress | None = None,
) -> CaptureResult:
    """Capture `config.object` on the rig `opts` describes; build each new sequence's cloud when
    the rig is calibrated. Raises EnrollError subclasses for everything a user can fix."""
    obj = ObjectDir(config.root, config.object)  # refuses unsafe names
    plan_sequences(obj, config)  # refuse before touching hardware, not after the object is placed
    rig = make_rig(opts, ask, config.object)
    with rig:
        probe = rig.camera.read()
        T = _rig_calibration(config.root, opts, rig.camera, probe.intrinsics)
        cfg = replace(config, T_cam_table=T)
        result = capture_object(rig, cfg, progress)
    if T is not None:
        from enroll.clouds import write_sequence_cloud

        for seq in result.captured:
            write_sequence_cloud(obj.sequence(seq.index))
    return result
