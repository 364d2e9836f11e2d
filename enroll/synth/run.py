"""`enroll synthesize`: plan the shards of each object, write them (in parallel), then the manifest.

Each shard is one task, a pure function of (task, seed, config): the same command gives
byte-identical shards on any number of workers. Tasks run in local processes (`workers`), each
writing its own shards; `scheduler` sends the same tasks to a Dask cluster instead.

One run at a time writes a shard folder: `fileio.writer_lock` on `<out>/<name>/`, taken before
anything there is touched and held to the end (a second run is refused in one line naming the
first; the kernel drops the lock of a killed run). An interrupted run leaves only complete
shards (written under temporary names, renamed into place when finished) and no manifest naming
anything missing or different: the manifest is written last, and a run that will replace or
remove a shard removes the old manifest first. `resume` keeps a shard only if its bytes are the
ones the previous manifest recorded (sha256; with no manifest, only if it reads back whole) and
it was made by this command (its `plan_digest`); it writes the rest.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import h5py
import numpy as np

from enroll.dataset import now_iso, read_json, write_json
from enroll.errors import EnrollError, InvalidInputError, StorageError
from enroll.fileio import fsync_dir, remove_stale_temps, writer_lock
from enroll.synth.backgrounds import require_scenes, scene_dirs
from enroll.synth.compositor import PoseConfig
from enroll.synth.plan import Plan, ShardTask, SplitBy, make_plan
from enroll.synth.scenes import SceneConfig
from enroll.synth.shard_jobs import SceneJob, ShardJob
from enroll.synth.source import SourceObject, SourceView
from enroll.synth.workers import run_jobs
from enroll.synth.writer import (
    COMPRESSIONS,
    SCHEMA_VERSION,
    ShardInfo,
    compression_args,
    sha256_file,
)

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MAX_SEED = 2**63 - 1  # the shards' `seed` attribute is an HDF5 int64
LOCK_WHAT = "enroll synthesize"

# Bytes on disk per raw byte of a sample's images, measured (datasets/README.md, Compression:
# 3600 mock samples at crop 320). The space check takes 0.8 of it, so that what it refuses
# would not have fit; a run it lets through can still meet a full disk (one line, nothing lost).
SIZE_RATIO = {"none": 1.0, "lzf": 0.65, "blosc-lz4": 0.53, "gzip": 0.46, "blosc-zstd": 0.45}


class SynthProgress(Protocol):
    """What a caller hears while shards are written (the CLI draws a bar).

    `samples_done(name, shard, done)`: `done` samples of the shard file `shard` are made, every
    `shard_jobs.PROGRESS_EVERY` samples (from worker processes too; possibly after its `shard_done`, so keep
    the largest). It is optional: a progress object without it hears only `shard_done`.
    """

    def started(self, name: str, samples: int, shards: int, skipped: int) -> None: ...

    def shard_done(self, name: str, info: ShardInfo) -> None: ...

    def samples_done(self, name: str, shard: str, done: int) -> None: ...


class SampleCount:
    """Samples made so far of each object, from `samples_done` and `shard_done` reports (which
    may arrive out of order: the largest count per shard file holds)."""

    def __init__(self) -> None:
        self._made: dict[tuple[str, str], int] = {}

    def update(self, name: str, shard: str, done: int) -> int:
        """Record `done` samples of `name`'s shard file `shard`; returns `name`'s total."""
        key = (name, shard)
        self._made[key] = max(self._made.get(key, 0), done)
        return sum(v for (n, _), v in self._made.items() if n == name)


@dataclass(frozen=True)
class SynthConfig:
    """One `enroll synthesize` run. out: where `<name>/` shard folders go (default
    <root>/shards). workers: local processes (0 = one per core)."""

    objects: tuple[str, ...]
    root: Path = Path("datasets")
    out: Path | None = None
    n: int = 3600
    pose: PoseConfig = field(default_factory=PoseConfig)
    shard_size: int = 1000
    split_by: SplitBy = "view"
    val_fraction: float = 0.2
    seed: int = 0
    compression: str = "blosc-lz4"
    workers: int = 0
    resume: bool = False
    overwrite: bool = False
    scheduler: str | None = None
    command: str = ""
    scenes: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if self.shard_size < 1:
            raise InvalidInputError("--shard-size must be at least 1")
        if self.compression not in COMPRESSIONS:
            raise InvalidInputError(
                f"unknown compression {self.compression!r}: use one of {', '.join(COMPRESSIONS)}"
            )
        if self.scenes < 0:
            raise InvalidInputError("--scenes must be 0 or more")
        if self.resume and self.overwrite:
            raise InvalidInputError("--resume and --overwrite exclude each other")
        if self.n < 0:
            raise InvalidInputError(f"--n {self.n}: give 0 or more pose samples")
        if self.n == 0 and self.scenes == 0:
            raise InvalidInputError(
                "--n 0 and no --scenes: nothing to synthesize (give --n N pose samples, "
                "--scenes M segmentation scenes, or both)"
            )
        if not 0 <= self.seed <= MAX_SEED:
            raise InvalidInputError(
                f"--seed {self.seed}: use a whole number from 0 to {MAX_SEED} (2**63 - 1)"
            )
        if self.workers < 0:
            raise InvalidInputError(
                f"--workers {self.workers}: give 0 (one per core) or a number of processes"
            )
        for flag, v in (
            ("--jitter", self.pose.jitter_px),
            ("--max-occlusion", self.pose.max_occlusion),
            ("--red-beta", self.pose.red_beta),
            ("--val-fraction", self.val_fraction),
        ):
            if not math.isfinite(v):
                raise InvalidInputError(f"{flag} {v}: give a finite number")

    @property
    def out_dir(self) -> Path:
        return self.out if self.out is not None else self.root / "shards"


@dataclass(frozen=True)
class ObjectResult:
    name: str
    path: Path
    train: int
    val: int
    shards: tuple[ShardInfo, ...]
    written: int
    kind: str = "pose"


# ---------------------------------------------------------------- planning


def _digest(obj: dict) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _check_sizes(name: str, views: Sequence[SourceView], scenes: Sequence[Path], S: int) -> None:
    w = min(v.width for v in views)
    h = min(v.height for v in views)
    if S > min(w, h):
        raise InvalidInputError(
            f"--crop {S} is larger than {name}'s images ({w}x{h}): use --crop {min(w, h)} or less"
        )
    for p in scenes:
        m = read_json(p / "scene.json")
        if S > min(int(m["width"]), int(m["height"])):
            raise InvalidInputError(
                f"--crop {S} is larger than the background {p.name} ({m['width']}x{m['height']}): "
                "render or add larger scenes (enroll backgrounds render --width W --height H)"
            )


def _recorded(d: Path) -> dict[str, dict] | None:
    """The previous manifest's entries by file name (None: no manifest); a manifest that cannot
    be trusted is one line, not a guess."""
    from enroll.shards import read_manifest

    if not (d / MANIFEST).exists():
        return None
    try:
        m = read_manifest(d)
    except StorageError as e:
        raise StorageError(
            f"{e}; --resume needs it to know which shards are whole: delete it to keep only the "
            "shards that read back whole, or --overwrite to write them all again"
        ) from e
    return {e["file"]: e for e in m["shards"]}


def _plan_digest(f: h5py.File, group: str) -> str | None:
    v = f[group].attrs.get("plan_digest")
    return v.decode() if isinstance(v, bytes) else v


def _keepable(p: Path, t: ShardTask, digest: str, group: str, recorded) -> ShardInfo | None:
    """The shard at `p` if --resume may keep it for task `t`: made by this command (its
    plan_digest) with the right row count, and its bytes the ones the previous manifest recorded
    (`recorded`: file -> entry) or, with no manifest, every dataset reading back whole."""
    n = len(t.indices)
    try:
        size = p.stat().st_size
        with h5py.File(p, "r") as f:
            g = f[group]
            if (
                _plan_digest(f, group) != digest
                or not len(g)
                or any(len(ds) != n for ds in g.values())
            ):
                return None
            if recorded is None:
                for ds in g.values():  # every chunk decoded: a flipped byte fails its filter
                    for a in range(0, n, 64):
                        ds[a : a + 64]
    except (OSError, KeyError, ValueError, RuntimeError, TypeError):
        return None
    if recorded is not None:
        e = recorded.get(t.file)
        if e is None or (e["bytes"], e["samples"], e["split"]) != (size, n, t.split):
            return None
    sha = sha256_file(p)
    if recorded is not None and sha != recorded[t.file]["sha256"]:
        return None
    return ShardInfo(t.file, t.split, n, sha, size)


def _remove_manifest(d: Path) -> None:
    """Before any shard is replaced or removed: a manifest names only shards that are there."""
    try:
        (d / MANIFEST).unlink()
    except FileNotFoundError:
        return
    fsync_dir(d)


def _sort_out(
    d: Path, tasks: list[ShardTask], digest: str, group: str, config: SynthConfig
) -> tuple[list[ShardInfo], list[ShardTask]]:
    """(shards kept, tasks to write) in folder `d` (its lock held); removes what is replaced."""
    existing = sorted(d.glob("*.h5"))
    if not existing and not (d / MANIFEST).exists():
        return [], list(tasks)
    if config.overwrite:
        _remove_manifest(d)
        for p in existing:
            p.unlink()
        return [], list(tasks)
    if not config.resume:
        raise StorageError(
            f"{d} already holds shards: --resume to finish an interrupted run, "
            "--overwrite to start again"
        )
    recorded = _recorded(d)
    kept: list[ShardInfo] = []
    todo: list[ShardTask] = []
    for t in tasks:
        info = _keepable(d / t.file, t, digest, group, recorded)
        if info is not None:
            kept.append(info)
        else:
            todo.append(t)
    if todo:
        _remove_manifest(d)
    for t in todo:
        (d / t.file).unlink(missing_ok=True)
    return kept, todo


def synthesize_object(
    name: str, config: SynthConfig, progress: SynthProgress | None = None
) -> ObjectResult:
    """Write <out>/<name>/{train,val}-NNNNN.h5 and manifest.json for one object."""
    from enroll.synth.source import load_source

    src = load_source(config.root, name)
    scenes = tuple(require_scenes(config.root))
    S = config.pose.crop
    _check_sizes(name, src.views, scenes, S)
    compression_args(config.compression)  # fails early if hdf5plugin is missing
    plan = make_plan(config.n, len(src.views), config.split_by, config.val_fraction, config.seed)
    others = []
    from enroll.dataset import list_objects

    for o in list_objects(config.root):
        if o.name != name and (o.path / "alignment.json").exists():
            try:
                others.extend(load_source(config.root, o.name).views)
            except EnrollError as e:
                log.warning("%s not used as an occluder: %s", o.name, e)
    content = {
        "schema_version": SCHEMA_VERSION,
        "object": name,
        "class_id": src.class_id,
        "n": config.n,
        "seed": config.seed,
        "split_by": config.split_by,
        "val_fraction": config.val_fraction,
        "shard_size": config.shard_size,
        "pose": asdict(config.pose),
        "compression": config.compression,
        "views": [[v.sequence, v.view, np.round(v.T_cam_obj, 9).tolist()] for v in src.views],
        "occluders": [[v.seq_path.parent.name, v.seq_path.name, v.view] for v in others],
        "scenes": [p.name for p in scenes],
        "symmetry": src.symmetry_json,
    }
    digest = _digest(content)
    attrs = {
        "schema_version": SCHEMA_VERSION,
        "kind": "pose",
        "plan_digest": digest,
        "class_names": {str(src.class_id): name},
        "crop_size": S,
        "red_beta": config.pose.red_beta,
        "red_color": list(config.pose.red_color),
        "blend": config.pose.blend,
        "jitter_px": config.pose.jitter_px,
        "max_occlusion": config.pose.max_occlusion,
        "depth_scale": float(src.views[0].depth_scale),
        "symmetry": {name: src.symmetry_json},
        "seed": config.seed,
    }

    def job(t: ShardTask, p: Path) -> ShardJob:
        return ShardJob(
            t, p, plan, src.views, tuple(others), scenes, src.class_id, src.symmetry,
            config.pose, config.compression, {**attrs, "split": t.split, "shard": t.number},
        )  # fmt: skip

    extra = {
        "kind": "pose",
        "objects": {name: src.class_id},
        "classes": {str(src.class_id): name},
        "split_by": config.split_by,
        "rotations_per_view": plan.n_rot,
        "views": len(src.views),
        "crop_size": S,
        "encoding": {"red_beta": config.pose.red_beta, "red_color": list(config.pose.red_color)},
        "pose_config": asdict(config.pose),
        "symmetry": {name: src.symmetry_json},
    }
    return _write_dataset(name, plan, "pose", job, digest, extra, config, progress)


def _write_dataset(
    name: str,
    plan: Plan,
    group: str,
    make_job,
    digest: str,
    extra: dict,
    config: SynthConfig,
    progress: SynthProgress | None,
) -> ObjectResult:
    """The shards of one dataset folder: keep what --resume may keep, write the rest, then the
    manifest (last, atomically)."""
    d = config.out_dir / name
    with writer_lock(d, LOCK_WHAT):  # before anything in d is touched, to the manifest
        remove_stale_temps(d)  # a killed writer's; no other writer of d is running
        for p in d.glob("*.partial"):  # an older enroll's unfinished shards
            p.unlink()
        tasks = plan.shards(config.shard_size)
        kept, todo = _sort_out(d, tasks, digest, group, config)
        jobs = [make_job(t, d / t.file) for t in todo]
        return _run_and_record(name, d, plan, tasks, kept, jobs, digest, extra, config, progress)


def _run_and_record(
    name: str,
    d: Path,
    plan: Plan,
    tasks: list[ShardTask],
    kept: list[ShardInfo],
    jobs: list,
    digest: str,
    extra: dict,
    config: SynthConfig,
    progress: SynthProgress | None,
) -> ObjectResult:
    """Write the jobs' shards, then the manifest of every shard of the folder."""
    if progress is not None:
        progress.started(name, sum(len(j.task.indices) for j in jobs), len(jobs), len(kept))
    told = getattr(progress, "samples_done", None)  # optional in the protocol
    written = run_jobs(
        jobs,
        config.workers,
        config.scheduler,
        lambda info: progress.shard_done(name, info) if progress else None,
        (lambda file, n: told(name, file, n)) if told is not None else None,
    )
    order = {t.file: k for k, t in enumerate(tasks)}
    infos = sorted(kept + written, key=lambda s: order[s.file])
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "samples": {"train": len(plan.train), "val": len(plan.val)},
        "shards": [asdict(s) for s in infos],
        "val_fraction": config.val_fraction,
        "n": plan.n,
        "seed": config.seed,
        "compression": config.compression,
        **extra,
        "plan_digest": digest,
        "command": config.command,
        "created": now_iso(),
    }
    write_json(d / MANIFEST, manifest)
    return ObjectResult(
        name, d, len(plan.train), len(plan.val), tuple(infos), len(written), extra["kind"]
    )


def synthesize(config: SynthConfig, progress: SynthProgress | None = None) -> list[ObjectResult]:
    """Pose shards of every object in `config.objects`, then (with `config.scenes`) one folder
    of segmentation scenes over all of them."""
    if not config.objects:
        raise InvalidInputError("no object to synthesize: give --object NAME or --all")
    _check_space(config)
    out = [synthesize_object(n, config, progress) for n in config.objects] if config.n else []
    if config.scenes:
        out.append(synthesize_scenes(config, progress))
    return out


def _common_size(scenes: Sequence[Path], warn: bool = True) -> tuple[list[Path], tuple[int, int]]:
    """The background scenes of the most common size (H, W) and that size: one image size per
    segmentation dataset."""
    sizes = [
        (int(m["height"]), int(m["width"])) for m in (read_json(p / "scene.json") for p in scenes)
    ]
    size = max(set(sizes), key=lambda s: (sizes.count(s), s))
    skipped = len([s for s in sizes if s != size])
    if skipped and warn:
        log.warning("%d background scenes are not %dx%d and are not used", skipped, *size[::-1])
    return [p for p, s in zip(scenes, sizes) if s == size], size


def _gb(b: float) -> str:
    return f"{b / 1e9:.1f} GB" if b >= 1e8 else f"{b / 1e6:.1f} MB"


def _check_space(config: SynthConfig) -> None:
    """Refuse up front a run whose shards would not fit on the disk of `config.out_dir`: at least
    (0.8 of the measured bytes per sample of its compression) x samples, against the free space
    plus the shards already in the folders it replaces or keeps."""
    ratio = 0.8 * SIZE_RATIO[config.compression]
    S = config.pose.crop
    need = 0.0
    if config.n:
        need += len(config.objects) * config.n * ratio * S * S * 6  # rgb, mask, uint16 depth
    dirs = scene_dirs(config.root) if config.scenes else []
    if dirs:
        _, (H, W) = _common_size(dirs, warn=False)
        P = config.scene.max_objects  # obj_mask: all but empty where compressed
        per = (
            H * W * (9 + (P if config.compression == "none" else 0))
        )  # rgb, label, instance, depth
        need += config.scenes * ratio * per
    out = config.out_dir
    names = list(config.objects) + ([scenes_name(config.objects)] if config.scenes else [])
    there = sum(p.stat().st_size for n in names for p in (out / n).glob("*.h5"))
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not os.access(probe, os.W_OK):
        return  # a read-only folder: writing it says so (its free space is beside the point)
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return  # nothing to measure: writing will say what is wrong
    if need > free + there:
        what = " and ".join(
            (
                [
                    f"--n {config.n}"
                    + (f" x {len(config.objects)} objects" if len(config.objects) > 1 else "")
                ]
                if config.n
                else []
            )
            + ([f"--scenes {config.scenes}"] if dirs else [])
        )
        raise StorageError(
            f"{what} would take at least {_gb(need)} in {out} ({config.compression}, crop {S}), "
            f"and {_gb(free + there)} is free there: free some space, use a smaller --n, "
            "or --out on a larger disk"
        )


def scenes_name(objects: Sequence[str]) -> str:
    return f"{objects[0]}_scenes" if len(objects) == 1 else "scenes"


def synthesize_scenes(config: SynthConfig, progress: SynthProgress | None = None) -> ObjectResult:
    """Write <out>/<scenes_name>/{train,val}-NNNNN.h5 (group /seg) and manifest.json."""
    from enroll.synth.source import load_source

    srcs: list[SourceObject] = [load_source(config.root, n) for n in config.objects]
    scenes, size = _common_size(require_scenes(config.root))
    classes = {str(s.class_id): s.name for s in srcs}
    class_of = {s.name: s.class_id for s in srcs}
    top = max(s.class_id for s in srcs)
    bg_names = sorted(
        {n for p in scenes for n in read_json(p / "scene.json").get("classes", {}).values()}
        - set(class_of)
    )
    for k, n in enumerate(bg_names):  # the scenes' own classes after the objects'
        class_of[n] = top + 1 + k
        classes[str(top + 1 + k)] = n
    name = scenes_name(config.objects)
    n = config.scenes
    n_val = int(round(config.val_fraction * n))
    rng = np.random.default_rng([config.seed, 5])
    is_val = np.zeros(n, bool)
    is_val[rng.permutation(n)[:n_val]] = True
    idx = np.arange(n)
    plan = Plan(n, 1, 1, "sample", config.val_fraction, config.seed,
                tuple(idx[~is_val].tolist()), tuple(idx[is_val].tolist()))  # fmt: skip
    content = {
        "schema_version": SCHEMA_VERSION, "kind": "seg", "objects": sorted(class_of.items()),
        "n": n, "seed": config.seed, "val_fraction": config.val_fraction,
        "shard_size": config.shard_size, "scene": asdict(config.scene),
        "compression": config.compression, "scenes": [p.name for p in scenes],
        "views": [[s.name, [[v.sequence, v.view, np.round(v.T_cam_obj, 9).tolist()] for v in s.views]] for s in srcs],
    }  # fmt: skip
    digest = _digest(content)
    attrs = {
        "schema_version": SCHEMA_VERSION, "kind": "seg", "plan_digest": digest,
        "class_names": classes, "depth_scale": float(srcs[0].views[0].depth_scale),
        "max_objects": config.scene.max_objects, "instance_offset": config.scene.max_objects,
        "blend": config.scene.blend, "symmetry": {s.name: s.symmetry_json for s in srcs},
        "seed": config.seed,
    }  # fmt: skip
    objects = tuple((s.class_id, s.views) for s in srcs)

    def job(t: ShardTask, p: Path) -> SceneJob:
        return SceneJob(t, p, config.seed, objects, tuple(scenes), size, class_of, config.scene,
                        config.compression, {**attrs, "split": t.split, "shard": t.number})  # fmt: skip

    extra = {
        "kind": "seg", "objects": {s.name: s.class_id for s in srcs}, "classes": classes,
        "image_size": list(size), "max_objects": config.scene.max_objects,
        "scene_config": asdict(config.scene),
        "symmetry": {s.name: s.symmetry_json for s in srcs},
    }  # fmt: skip
    return _write_dataset(name, plan, "seg", job, digest, extra, config, progress)


def aligned_objects(root: Path) -> tuple[str, ...]:
    """Every enrolled object under root with an alignment.json."""
    from enroll.dataset import list_objects

    names = tuple(o.name for o in list_objects(root) if (o.path / "alignment.json").exists())
    if not names:
        raise EnrollError(
            f"no aligned object under {root}: capture one (enroll capture), then enroll align"
        )
    return names
