"""Capture an object: one empty-plate frame, then per sequence a resting pose and a full turn.

The code here talks to a `Rig` only through the protocols in `enroll.devices.base`; it never knows
whether it drives a RealSense and a Dynamixel, a recording or the simulator.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from enroll.capture.masks import MaskConfig, MaskMaker
from enroll.capture.settle import SettleConfig, settled_frame
from enroll.capture.volume import PlateVolume
from enroll.dataset import (
    CameraRecord,
    ObjectDir,
    ObjectRecord,
    SequenceRecord,
    ViewRecord,
    damaged_message,
    list_objects,
    write_json,
    write_png,
)
from enroll.devices.base import GroundTruthCamera, RGBDFrame, Rig
from enroll.errors import DeviceError, InvalidInputError, StorageError
from enroll.fileio import writer_lock

log = logging.getLogger(__name__)


MAX_SEQUENCES = 1000  # seq_000 .. seq_999
MAX_VIEWS = 1000  # 000.png .. 999.png


@dataclass(frozen=True)
class CaptureConfig:
    """What to capture and where.

    T_cam_table: (4, 4) from calibration (rig.json), copied into every sequence.json; None before
    calibration (the masks then lack the plate-volume restriction).
    settle: how frames are read after every plate move and stage change (the first ones after a
    move are stale or blurred; see enroll.capture.settle).
    """

    object: str
    root: Path = Path("datasets")
    sequences: int = 3
    views: int = 20
    resume: bool = False
    overwrite: bool = False
    turn_timeout_s: float = 10.0
    T_cam_table: tuple[tuple[float, ...], ...] | None = None
    mask: MaskConfig = field(default_factory=MaskConfig)
    settle: SettleConfig = field(default_factory=SettleConfig)
    notes: str = ""
    replace_damaged: bool = False  # the user agreed that --resume replaces damaged seq_NNN/

    def __post_init__(self) -> None:
        if self.sequences < 1 or self.views < 1:
            raise InvalidInputError("--sequences and --views must be at least 1")
        # The layout numbers sequences and views with three digits (seq_NNN/, NNN.png); the
        # count is also kept in object.json, so an absurd one must be refused before anything.
        if self.sequences > MAX_SEQUENCES or self.views > MAX_VIEWS:
            raise InvalidInputError(
                f"--sequences must be at most {MAX_SEQUENCES} and --views at most {MAX_VIEWS} "
                f"(got {self.sequences} and {self.views})"
            )
        if self.resume and self.overwrite:
            raise InvalidInputError("--resume and --overwrite exclude each other")
        if not self.turn_timeout_s > 0:
            raise InvalidInputError("--turn-timeout must be positive")


@dataclass(frozen=True)
class SequenceResult:
    index: int
    path: Path
    views: int
    seconds: float


@dataclass(frozen=True)
class CaptureResult:
    object_dir: Path
    captured: tuple[SequenceResult, ...]
    already_complete: tuple[int, ...]


class CaptureProgress(Protocol):
    """Told what happens, so the CLI can draw progress bars. Library code never prints."""

    def sequence_started(self, index: int, views: int) -> None: ...
    def view_done(self, index: int, view: int, angle_rad: float) -> None: ...
    def sequence_done(self, result: SequenceResult) -> None: ...


class _Silent:
    def sequence_started(self, index: int, views: int) -> None:
        pass

    def view_done(self, index: int, view: int, angle_rad: float) -> None:
        pass

    def sequence_done(self, result: SequenceResult) -> None:
        pass


@dataclass(frozen=True)
class CapturePlan:
    """What a run will do: capture `todo`, keep `done`; `damaged` are `seq_NNN/` folders among
    `todo` that hold views but cannot be read (their folders are replaced only once the user has
    agreed: `run_capture`'s `confirm`)."""

    todo: tuple[int, ...]
    done: tuple[int, ...]
    damaged: tuple[tuple[int, str], ...] = ()


def plan_sequences(obj: ObjectDir, config: CaptureConfig) -> CapturePlan:
    """This run's plan, or StorageError when it would replace complete sequences unasked."""
    if config.overwrite:
        return CapturePlan(tuple(range(config.sequences)), ())
    scan = obj.scan()
    done = tuple(s.index for s in scan.complete if s.index < config.sequences)
    damaged = tuple((s.index, why) for s, why in scan.damaged if s.index < config.sequences)
    if (done or damaged) and not config.resume:
        what = f"complete sequence(s) {', '.join(map(str, done))}" if done else "sequences"
        raise StorageError(
            f"object '{obj.name}' already has {what} in {obj.path}; use --resume to capture the "
            "missing ones or --overwrite to start again"
        )
    todo = tuple(i for i in range(config.sequences) if i not in done)
    return CapturePlan(todo, done, damaged)


def next_class_id(root: Path) -> int:
    """One more than the largest class id under `root` (reads, so checks, every object.json)."""
    ids = [rec.class_id for o in list_objects(root) if (rec := o.record()) is not None]
    return max(ids, default=0) + 1


def view_angles(views: int) -> np.ndarray:
    """(views,) evenly spaced plate angles in radians over one turn, starting at 0."""
    return np.arange(views) * (2.0 * math.pi / views)


class _Writer:
    """Writes images on worker threads (PNG encoding releases the GIL), so the next turn of the
    plate overlaps with compression. Errors surface at `wait()`."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="enroll-write")
        self._pending: list[Future[None]] = []

    def png(self, path: Path, image: np.ndarray) -> None:
        self._pending.append(self._pool.submit(write_png, path, image))

    def wait(self) -> None:
        pending, self._pending = self._pending, []
        for f in pending:
            f.result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _check_same_camera(frame: RGBDFrame, ref: RGBDFrame) -> None:
    if frame.color.shape != ref.color.shape or frame.intrinsics != ref.intrinsics:
        raise DeviceError(
            "the camera changed resolution or intrinsics during the capture "
            f"({ref.intrinsics.width}x{ref.intrinsics.height} -> "
            f"{frame.intrinsics.width}x{frame.intrinsics.height})"
        )


def capture_object(
    rig: Rig, config: CaptureConfig, progress: CaptureProgress | None = None
) -> CaptureResult:
    """Capture `config.sequences` sequences of `config.views` views of one object.

    The rig must be connected. Each sequence is written into `seq_NNN.partial/` and renamed into
    place when complete, so an interrupted run leaves no sequence marked complete and `resume`
    carries on at the first incomplete one.
    """
    obj = ObjectDir(config.root, config.object)
    # One writer per object folder, taken before anything in it is read or deleted (a second
    # capture used to delete the first's .partial and mark sequences complete without views).
    with writer_lock(obj.path, "enroll capture"):
        return _capture_locked(rig, config, obj, progress or _Silent())


def _capture_locked(
    rig: Rig, config: CaptureConfig, obj: ObjectDir, progress: CaptureProgress
) -> CaptureResult:
    plan = plan_sequences(obj, config)
    if plan.damaged and not config.replace_damaged:
        index, why = plan.damaged[0]
        raise StorageError(damaged_message(obj, obj.sequence(index), why))
    todo, done = plan.todo, plan.done
    if not todo:
        log.info("all %d sequences of %s are complete", config.sequences, obj.name)
        return CaptureResult(obj.path, (), tuple(done))
    rec = obj.record()
    if rec is None:
        obj.write_record(
            ObjectRecord(
                name=obj.name,
                class_id=next_class_id(config.root),
                notes=config.notes,
                sequences=config.sequences,
            )
        )
    elif config.sequences > rec.sequences:
        obj.write_record(replace(rec, sequences=config.sequences))

    backend = {"camera": rig.camera.describe(), "turntable": rig.turntable.describe()}
    rig.turntable.home()
    rig.stage.clear()
    background = settled_frame(rig.camera, config.settle).frame
    log.info(
        "background frame taken (%dx%d)", background.intrinsics.width, background.intrinsics.height
    )

    volume = None
    if config.T_cam_table is not None:
        volume = PlateVolume(np.array(config.T_cam_table))
    masker = MaskMaker(
        background.color,
        background.depth,
        background.intrinsics.K,
        background.depth_scale,
        config.mask,
        volume,
    )

    results = []
    writer = _Writer()
    try:
        for index in todo:
            results.append(
                _capture_sequence(
                    rig, config, obj, index, background, masker, backend, writer, progress
                )
            )
    finally:
        writer.close()
    return CaptureResult(obj.path, tuple(results), tuple(done))


def _capture_sequence(
    rig: Rig,
    config: CaptureConfig,
    obj: ObjectDir,
    index: int,
    background: RGBDFrame,
    masker: MaskMaker,
    backend: dict[str, dict[str, str]],
    writer: _Writer,
    progress: CaptureProgress,
) -> SequenceResult:
    t0 = time.perf_counter()
    seq = obj.partial(index)
    if seq.path.exists():
        shutil.rmtree(seq.path)  # a leftover of an interrupted run: never complete, redo it
    seq.path.mkdir(parents=True)
    writer.png(seq.path / "background/color.png", background.color)
    writer.png(seq.path / "background/depth.png", background.depth)

    rig.turntable.home()
    rig.stage.place_object(index)
    progress.sequence_started(index, config.views)
    truth = isinstance(rig.camera, GroundTruthCamera)
    gt_views: list[dict[str, object]] = []
    views: list[ViewRecord] = []
    T_cam_table_true = None
    for i, target in enumerate(view_angles(config.views)):
        # The label is the *measured* angle: the plate stops short of the target by up to a
        # degree (backlash, the servo's deadband), the encoder reads where it really is.
        angle = rig.turntable.rotate_to(float(target), timeout_s=config.turn_timeout_s)
        frame = settled_frame(rig.camera, config.settle).frame
        _check_same_camera(frame, background)
        mask = masker(frame.color, frame.depth)
        name = f"{i:03d}.png"
        writer.png(seq.path / "color" / name, frame.color)
        writer.png(seq.path / "depth" / name, frame.depth)
        writer.png(seq.path / "mask" / name, mask.astype(np.uint8) * 255)
        views.append(
            ViewRecord(
                i,
                float(angle),
                float(frame.timestamp),
                f"color/{name}",
                f"depth/{name}",
                f"mask/{name}",
            )
        )
        if truth:
            gt = rig.camera.ground_truth()  # type: ignore[attr-defined]
            writer.png(seq.path / "gt" / "mask" / name, gt.mask.astype(np.uint8) * 255)
            T_cam_table_true = gt.T_cam_table
            gt_views.append(
                {
                    "index": i,
                    "angle_rad_true": float(gt.plate_angle_rad),
                    "T_cam_obj": None
                    if gt.T_cam_obj is None
                    else np.asarray(gt.T_cam_obj).tolist(),
                }
            )
        progress.view_done(index, i, float(angle))

    writer.wait()
    if truth:
        write_json(
            seq.path / "gt" / "poses.json",
            {"T_cam_table": np.asarray(T_cam_table_true).tolist(), "views": gt_views},
        )
    seq.write_record(
        SequenceRecord(
            complete=True,
            camera=CameraRecord.from_intrinsics(background.intrinsics, background.depth_scale),
            T_cam_table=config.T_cam_table,
            backend=backend,
            views=tuple(views),
        )
    )
    final = obj.commit_partial(index)
    result = SequenceResult(index, final.path, len(views), time.perf_counter() - t0)
    log.info("sequence %d complete: %d views in %.1f s", index, len(views), result.seconds)
    progress.sequence_done(result)
    return result
