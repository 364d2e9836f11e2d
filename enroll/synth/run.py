"""`enroll synthesize`: plan the shards of each object, write them (in parallel), then the manifest.

Each shard is one task, a pure function of (task, seed, config): the same command gives
byte-identical shards on any number of workers. Tasks run in local processes (`workers`), each
writing its own shards; `scheduler` sends the same tasks to a Dask cluster instead.

An interrupted run leaves only complete shards (they are renamed into place when finished) and
no manifest naming anything missing: the manifest is written last. `resume` keeps the shards
already there that match this command (their `plan_digest` attribute) and writes the rest.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import h5py
import numpy as np

from enroll.dataset import now_iso, read_json, write_json
from enroll.errors import EnrollError, InvalidInputError, StorageError
from enroll.synth.backgrounds import require_scenes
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


def _shard_ok(path: Path, digest: str, n: int, group: str = "pose") -> bool:
    try:
        with h5py.File(path, "r") as f:
            g = f[group]
            return g.attrs.get("plan_digest") == digest and all(len(d) == n for d in g.values())
    except (OSError, KeyError):
        return False


def _prepare_dir(d: Path, config: SynthConfig) -> None:
    for p in d.glob("*.partial"):  # left by an interrupted run: never listed, never complete
        p.unlink()
    existing = sorted(d.glob("*.h5")) + ([d / MANIFEST] if (d / MANIFEST).exists() else [])
    if not existing:
        return
    if config.overwrite:
        for p in existing:
            p.unlink()
    elif not config.resume:
        raise StorageError(
            f"{d} already holds shards: --resume to finish an interrupted run, "
            "--overwrite to start again"
        )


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
    d.mkdir(parents=True, exist_ok=True)
    _prepare_dir(d, config)
    tasks = plan.shards(config.shard_size)
    kept: list[ShardInfo] = []
    jobs = []
    for t in tasks:
        p = d / t.file
        if config.resume and p.exists() and _shard_ok(p, digest, len(t.indices), group):
            size = p.stat().st_size
            kept.append(ShardInfo(t.file, t.split, len(t.indices), sha256_file(p), size))
            continue
        p.unlink(missing_ok=True)
        jobs.append(make_job(t, p))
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
    out = [synthesize_object(n, config, progress) for n in config.objects] if config.n else []
    if config.scenes:
        out.append(synthesize_scenes(config, progress))
    return out


def scenes_name(objects: Sequence[str]) -> str:
    return f"{objects[0]}_scenes" if len(objects) == 1 else "scenes"


def synthesize_scenes(config: SynthConfig, progress: SynthProgress | None = None) -> ObjectResult:
    """Write <out>/<scenes_name>/{train,val}-NNNNN.h5 (group /seg) and manifest.json."""
    from enroll.synth.source import load_source

    srcs: list[SourceObject] = [load_source(config.root, n) for n in config.objects]
    scenes = list(require_scenes(config.root))
    sizes = [
        (int(m["height"]), int(m["width"])) for m in (read_json(p / "scene.json") for p in scenes)
    ]
    size = max(set(sizes), key=lambda s: (sizes.count(s), s))  # one image size per dataset
    skipped = len([s for s in sizes if s != size])
    if skipped:
        log.warning("%d background scenes are not %dx%d and are not used", skipped, *size[::-1])
    scenes = [p for p, s in zip(scenes, sizes) if s == size]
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
