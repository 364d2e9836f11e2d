"""`enroll demo` as one library call: the whole enrollment on the simulated rig.

calibrate → capture each demo object (3 sequences × 20 views) → align --auto (registration and
symmetry detection) → its mesh (enroll mesh) → render background scenes → synthesize the pose samples (and segmentation
scenes) → the HTML report. Every stage reuses what an earlier run left under the root (rig.json,
complete sequences, alignment.json, a current mesh, scenes, finished shards), so running it again is cheap and an
interrupted demo carries on.

Progress is told through `DemoProgress` (the CLI draws a bar per stage); library code never prints.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Protocol

from enroll.errors import InvalidInputError

log = logging.getLogger(__name__)

DEMO_OBJECTS = ("hand_weight",)
"""The default: the paper's symmetric dumbbell (continuous about its axis, flips), the object
that shows every stage at work. `--objects` takes any of the simulated rig's demo objects."""


class DemoProgress(Protocol):
    """What a caller hears. `stage` names are stable: "calibrate", "capture <obj>",
    "align <obj>", "mesh <obj>", "backgrounds", "synthesize <obj>", "scenes", "report"."""

    def stage_started(self, stage: str, total: Optional[int]) -> None: ...

    def stage_advanced(self, stage: str, done: int, total: Optional[int]) -> None: ...

    def stage_done(self, stage: str, seconds: float, note: str) -> None: ...


class _Silent:
    def stage_started(self, stage: str, total: Optional[int]) -> None:
        pass

    def stage_advanced(self, stage: str, done: int, total: Optional[int]) -> None:
        pass

    def stage_done(self, stage: str, seconds: float, note: str) -> None:
        pass


@dataclass(frozen=True)
class DemoConfig:
    """objects: simulated demo objects. n: pose samples per object (a multiple of
    sequences × views). scenes: segmentation scenes over all objects (0: none). backgrounds:
    tote scenes rendered (kept when the root has that many). jitter: the pose crop's centre moves
    up to this many pixels off the object origin (wider than synthesize's default 8, so the
    network has to find the object in the crop as the paper's, cut around a segment, must).
    workers: synthesis processes (0 = one per core). report: write the HTML report at the end."""

    root: Path = Path("datasets")
    objects: tuple[str, ...] = DEMO_OBJECTS
    sequences: int = 3
    views: int = 20
    n: int = 3600
    scenes: int = 20
    backgrounds: int = 12
    calib_angles: int = 12
    jitter: float = 32.0
    workers: int = 0
    seed: int = 0
    report: bool = True

    def __post_init__(self) -> None:
        if not self.objects:
            raise InvalidInputError("--objects: give at least one demo object")
        if len(set(self.objects)) != len(self.objects):
            raise InvalidInputError("--objects: each object once")
        per = self.sequences * self.views
        if self.n < per or self.n % per:
            raise InvalidInputError(
                f"--n must be a positive multiple of {per} (sequences × views), got {self.n}"
            )
        if self.backgrounds < 1:
            raise InvalidInputError("--backgrounds must be at least 1")
        if self.scenes < 0:
            raise InvalidInputError("--scenes must be 0 or more")


@dataclass(frozen=True)
class DemoResult:
    """Where everything went. shards: object → its shard folder; report: the HTML page (None when
    not written); stages: (stage, seconds, note) in order."""

    root: Path
    rig: Path
    objects: tuple[str, ...]
    shards: dict[str, Path]
    scenes: Optional[Path]
    report: Optional[Path]
    stages: tuple[tuple[str, float, str], ...] = field(default_factory=tuple)

    @property
    def seconds(self) -> float:
        return sum(s for _, s, _ in self.stages)


def _check_objects(objects: Sequence[str]) -> None:
    from enroll.devices.mock.objects import DEMO_OBJECTS as known

    bad = [o for o in objects if o not in known]
    if bad:
        raise InvalidInputError(
            f"--objects: {', '.join(bad)} is not a demo object (choose from {', '.join(known)})"
        )


def run_demo(config: DemoConfig, progress: DemoProgress | None = None) -> DemoResult:
    """Run every stage on the simulated rig under `config.root`. Raises EnrollError subclasses
    for what a user can fix (a read-only root, bad options)."""
    from enroll.align.auto import run_auto
    from enroll.calib import CalibConfig, rig_path
    from enroll.calib.session import run_calibration
    from enroll.capture.capture import CaptureConfig, SequenceResult
    from enroll.capture.session import run_capture
    from enroll.dataset import ObjectDir, ensure_writable
    from enroll.devices.select import RigOptions
    from enroll.mesh import CURRENT, build_mesh, mesh_status
    from enroll.synth.backgrounds import render_backgrounds, scene_dirs
    from enroll.synth.compositor import PoseConfig
    from enroll.synth.run import SampleCount, SynthConfig, scenes_name, synthesize

    p = progress if progress is not None else _Silent()
    _check_objects(config.objects)
    ensure_writable(config.root)
    root = config.root
    stages: list[tuple[str, float, str]] = []

    def ask(message: str) -> None:  # the simulated stage places things itself
        log.info("%s (demo: not waiting)", message)

    def done(stage: str, t0: float, note: str) -> None:
        s = time.perf_counter() - t0
        stages.append((stage, s, note))
        p.stage_done(stage, s, note)

    rig = RigOptions(backend="mock", seed=config.seed)

    # 1. calibration (kept when rig.json is there: the simulated rig is the same every time)
    t0 = time.perf_counter()
    p.stage_started("calibrate", config.calib_angles)
    if rig_path(root).exists():
        done("calibrate", t0, "rig.json kept")
    else:
        run = run_calibration(
            rig,
            root,
            ask,
            CalibConfig(n_angles=config.calib_angles),
            lambda d, t: p.stage_advanced("calibrate", d, t),
        )
        done("calibrate", t0, f"reprojection RMS {run.calibration.reprojection_rms_px:.2f} px")

    # 2. capture and 3. alignment, per object
    for name in config.objects:
        stage = f"capture {name}"
        obj = ObjectDir(root, name)
        have = len(obj.sequences()) if obj.path.exists() else 0
        t0 = time.perf_counter()
        total = config.sequences * config.views
        p.stage_started(stage, total)
        if have >= config.sequences:
            done(stage, t0, f"{have} sequences kept")
        else:

            class Told:
                views = 0

                def sequence_started(self, index: int, views: int) -> None:
                    pass

                def view_done(self, index: int, view: int, angle_rad: float) -> None:
                    self.views += 1
                    p.stage_advanced(stage, (index - have) * config.views + view + 1, total)

                def sequence_done(self, result: SequenceResult) -> None:
                    pass

            cap = CaptureConfig(
                object=name,
                root=root,
                sequences=config.sequences,
                views=config.views,
                resume=have > 0,
            )
            run_capture(rig, cap, ask, Told())
            done(stage, t0, f"{config.sequences} sequences × {config.views} views")

        stage = f"align {name}"
        t0 = time.perf_counter()
        p.stage_started(stage, None)
        if (obj.path / "alignment.json").exists():
            done(stage, t0, "alignment.json kept")
        else:
            r = run_auto(obj)
            fits = ", ".join(f"{r.best.fitness:.2f}" for r in r.registrations.values())
            done(stage, t0, f"symmetry {r.state.snapshot.symmetry.describe()}; fitness {fits}")

        stage = f"mesh {name}"
        t0 = time.perf_counter()
        p.stage_started(stage, None)
        if mesh_status(obj) == CURRENT:
            done(stage, t0, "mesh.ply kept")
        else:
            m = build_mesh(obj)
            closed = "closed" if m.closed else "NOT closed"
            done(stage, t0, f"{m.faces} faces, {closed}, unseen {100 * m.unseen_fraction:.1f} %")

    # 4. background scenes
    t0 = time.perf_counter()
    have = len(scene_dirs(root))
    want = config.backgrounds - have
    p.stage_started("backgrounds", max(want, 0))
    if want <= 0:
        done("backgrounds", t0, f"{have} scenes kept")
    else:
        render_backgrounds(
            root, want, config.seed, progress=lambda d, t: p.stage_advanced("backgrounds", d, t)
        )
        done("backgrounds", t0, f"{want} scenes rendered")

    # 5. synthesis: pose shards per object, then the segmentation scenes
    class Told2:
        def __init__(self) -> None:
            self.made = SampleCount()
            self.total: dict[str, int] = {}
            self.start: dict[str, float] = {}
            self.end: dict[str, float] = {}

        def started(self, name: str, samples: int, shards: int, skipped: int) -> None:
            self.total[name] = samples
            self.start[name] = self.end[name] = time.perf_counter()
            p.stage_started(self.stage(name), samples)

        def samples_done(self, name: str, shard: str, done: int) -> None:
            self.end[name] = time.perf_counter()
            p.stage_advanced(
                self.stage(name), self.made.update(name, shard, done), self.total[name]
            )

        def shard_done(self, name: str, info) -> None:
            self.samples_done(name, info.file, info.samples)

        def stage(self, name: str) -> str:
            return "scenes" if name == scenes_name(config.objects) else f"synthesize {name}"

    told = Told2()
    synth = SynthConfig(
        objects=tuple(config.objects),
        root=root,
        n=config.n,
        pose=PoseConfig(jitter_px=config.jitter),
        seed=config.seed,
        workers=config.workers,
        resume=True,  # keeps every shard of an earlier identical run; writes the rest
        scenes=config.scenes,
        command="enroll demo",
    )
    results = synthesize(synth, told)
    shards: dict[str, Path] = {}
    scenes: Path | None = None
    for r in results:
        stage = told.stage(r.name)
        what = "scenes" if r.kind == "seg" else "samples"
        note = (
            f"{r.train} train + {r.val} val {what} ({r.written} of {len(r.shards)} shards written)"
        )
        seconds = told.end.get(r.name, 0.0) - told.start.get(r.name, 0.0)
        stages.append((stage, seconds, note))
        p.stage_done(stage, seconds, note)
        if r.kind == "seg":
            scenes = r.path
        else:
            shards[r.name] = r.path

    # 6. the report (of the first object; `enroll report --object NAME` for the others)
    report: Path | None = None
    if config.report:
        from enroll.report import write_report

        t0 = time.perf_counter()
        p.stage_started("report", None)
        report = write_report(root, config.objects[0])
        done("report", t0, str(report))

    return DemoResult(
        root=root,
        rig=rig_path(root),
        objects=tuple(config.objects),
        shards=shards,
        scenes=scenes,
        report=report,
        stages=tuple(stages),
    )
