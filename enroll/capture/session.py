"""`enroll capture` as one library call: build the rig, check its calibration, capture, fuse clouds."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from enroll.capture.capture import (
    CaptureConfig,
    CapturePlan,
    CaptureProgress,
    CaptureResult,
    capture_object,
    next_class_id,
    plan_sequences,
)
from enroll.dataset import ObjectDir, damaged_message, ensure_writable
from enroll.devices.base import Camera, Intrinsics
from enroll.devices.select import RigOptions, make_rig
from enroll.errors import StorageError
from enroll.fileio import remove_stale_temps, writer_lock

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


@dataclass(frozen=True)
class CaptureRun:
    """What `run_capture` did: the capture, and the cloud.ply files it built."""

    result: CaptureResult
    clouds: tuple[Path, ...]


def run_capture(
    opts: RigOptions,
    config: CaptureConfig,
    ask: Callable[[str], None],
    progress: CaptureProgress | None = None,
    confirm: Callable[[str], bool] | None = None,
) -> CaptureRun:
    """Capture `config.object` on the rig `opts` describes, then give every complete, calibrated
    sequence without a cloud its cloud.ply (those of this run, and those finished before an
    interruption). Raises EnrollError subclasses for everything a user can fix.

    The object folder's writer lock is held for the whole run, before anything in it is read or
    deleted: a second capture (or `enroll clouds`) of the object is refused in one line.
    confirm(question): whether the user agrees to replace damaged sequence folders that
    --resume would capture again (None, --yes or no terminal: never; the run is refused).
    """
    obj = ObjectDir(config.root, config.object)  # refuses unsafe names
    ensure_writable(config.root)
    with writer_lock(obj.path, "enroll capture"):
        # Refuse before touching hardware, not after the person has placed the object.
        plan = plan_sequences(obj, config)
        next_class_id(config.root)  # a broken object.json is refused before the rig moves
        if plan.damaged:
            config = replace(config, replace_damaged=_agreed(obj, plan, confirm))
        rig = make_rig(opts, ask, config.object)
        with rig:
            probe = rig.camera.read()
            T = _rig_calibration(config.root, opts, rig.camera, probe.intrinsics)
            cfg = replace(config, T_cam_table=T)
            result = capture_object(rig, cfg, progress)
        return CaptureRun(result, build_missing_clouds(obj))


def _agreed(obj: ObjectDir, plan: CapturePlan, confirm: Callable[[str], bool] | None) -> bool:
    """True once the user agreed to replace the damaged folders; else StorageError (one line)."""
    names = ", ".join(obj.sequence(i).path.name for i, _ in plan.damaged)
    question = (
        f"{names} of {obj.name} cannot be read ({plan.damaged[0][1]}); "
        "--resume would delete its views and capture it again"
    )
    if (obj.path / "alignment.json").exists():
        question += " (its pose in alignment.json then no longer fits: align again after)"
    if confirm is not None and confirm(question):
        return True
    index, why = plan.damaged[0]
    raise StorageError(damaged_message(obj, obj.sequence(index), why))


def build_missing_clouds(obj: ObjectDir) -> tuple[Path, ...]:
    """Write cloud.ply for each complete sequence that has T_cam_table but no cloud yet."""
    from enroll.clouds import CLOUD_FILE, write_sequence_cloud

    built = []
    with writer_lock(obj.path, "enroll capture"):
        for seq in obj.scan().complete:  # `enroll info` reports a damaged one left alone
            remove_stale_temps(seq.path)  # a killed cloud writer's
            if (seq.path / CLOUD_FILE).exists() or seq.record().T_cam_table is None:
                continue
            built.append(write_sequence_cloud(seq))
            log.info("built %s", built[-1])
    return tuple(built)
