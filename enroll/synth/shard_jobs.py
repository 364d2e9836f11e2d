"""One shard, made and written in a worker: the job (picklable, no open files) and the
function that turns it into a file. `enroll.synth.run` plans the jobs; `enroll.synth.workers`
runs them."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from enroll.synth.backgrounds import Scene, load_scene
from enroll.synth.compositor import PoseConfig, background_window, compose_pose, scene_depth_in
from enroll.synth.inplane import WarpSource
from enroll.synth.labels import Symmetry
from enroll.synth.occlusion import Patch, cut_out, scene_patches
from enroll.synth.plan import Plan, ShardTask, sample_rng
from enroll.synth.scenes import Pasted, SceneConfig, compose_scene
from enroll.synth.source import SourceView
from enroll.synth.writer import ShardInfo, ShardWriter, pose_fields, seg_fields

BACKGROUNDS_PER_SHARD = 6  # decoded once per shard: choosing among all would decode per sample
OCCLUDER_VIEWS_PER_SHARD = 6
PROGRESS_EVERY = 25  # samples between progress reports of a shard (a bar that moves, few messages)

Report = Callable[[int], None]  # a shard's samples made so far
Guard = Callable[[], None]  # raises to stop a shard: before each sample and before its rename


@dataclass(frozen=True)
class ShardJob:
    """Everything one worker needs for one shard (picklable, no open files)."""

    task: ShardTask
    path: Path
    plan: Plan
    views: tuple[SourceView, ...]
    occluder_views: tuple[SourceView, ...]
    scenes: tuple[Path, ...]
    class_id: int
    symmetry: Symmetry
    pose: PoseConfig
    compression: str
    attrs: dict


def _patches(views: Sequence[SourceView], max_side: int, unit: float) -> list[Patch]:
    """Cut-outs of these views, depth in units of `unit` metres."""
    out = []
    for v in views:
        color, depth, mask = v.load()
        d = depth.astype(np.float32) * np.float32(v.depth_scale / unit)
        p = cut_out(color, mask, d, max_side)
        if p is not None:
            out.append(p)
    return out


SCENE_CACHE = 12  # decoded scenes kept per process (~3 MB each at 640x480): shards share them


def _pose_scene(path: Path, unit: float, max_side: int) -> tuple[Scene, np.ndarray | None, tuple]:
    """(scene without labels, its depth in units of `unit` m, its instances' occluder patches),
    kept for the process's next shards (a worker writes several, from the same few scenes).
    The files' sizes and times are part of the key: a scene rewritten in place is read again."""
    stamp = []
    for name in ("scene.json", "color.png", "depth.png", "instance.png"):
        try:
            st = (path / name).stat()
            stamp.append((st.st_size, st.st_mtime_ns))
        except OSError:
            stamp.append(None)
    return _pose_scene_cached(path, tuple(stamp), unit, max_side)


@functools.lru_cache(maxsize=SCENE_CACHE)
def _pose_scene_cached(path: Path, stamp: tuple, unit: float, max_side: int):
    sc = load_scene(path, labels=False)
    d = scene_depth_in(sc.depth, sc.depth_scale, unit)
    patches = (
        () if sc.instance is None else tuple(scene_patches(sc.color, sc.instance, d, max_side))
    )
    return sc, d, patches


def write_shard(
    job: ShardJob, report: Report | None = None, guard: Guard | None = None
) -> ShardInfo:
    """Make and write one shard's samples; returns its ShardInfo. report(done) is called every
    PROGRESS_EVERY samples; guard (`ShardWriter`) before each sample and before the rename."""
    task, plan, S = job.task, job.plan, job.pose.crop
    split_code = 0 if task.split == "train" else 1
    rng = np.random.default_rng([plan.seed, 3, split_code, task.number])
    unit = job.views[0].depth_scale  # every sample's depth is in the capture's unit
    k = min(BACKGROUNDS_PER_SHARD, len(job.scenes))
    max_side = int(S * 0.6)
    chosen_scenes = [
        _pose_scene(job.scenes[i], unit, max_side)
        for i in sorted(rng.choice(len(job.scenes), k, replace=False))
    ]
    scenes = [(sc, d) for sc, d, _ in chosen_scenes]
    pool: list[Patch] = []
    if job.occluder_views:
        k = min(OCCLUDER_VIEWS_PER_SHARD, len(job.occluder_views))
        chosen = sorted(rng.choice(len(job.occluder_views), k, replace=False))
        pool += _patches([job.occluder_views[i] for i in chosen], max_side, unit)
    for _, _, patches in chosen_scenes:
        pool += patches
    if not pool:  # nothing else to occlude with: other views of the object itself
        k = min(OCCLUDER_VIEWS_PER_SHARD, len(job.views))
        chosen = sorted(rng.choice(len(job.views), k, replace=False))
        pool = _patches([job.views[i] for i in chosen], max_side, unit)
    fields = pose_fields(S)
    prepared: dict[int, WarpSource] = {}  # samples come view by view: each view decoded once
    with ShardWriter(
        job.path, task.split, "pose", fields, len(task.indices), job.compression, job.attrs, guard
    ) as w:
        for n_done, i in enumerate(task.indices, 1):
            r = sample_rng(plan.seed, i)
            view_no, rot = plan.source(i)
            v = job.views[view_no]
            src = prepared.get(view_no)
            if src is None:
                if len(prepared) >= 2:
                    prepared.pop(next(iter(prepared)))
                src = prepared[view_no] = WarpSource.of(*v.load())
            phi = plan.phi(i, float(r.random()))
            sc, sc_depth = scenes[int(r.integers(len(scenes)))]
            bg_rgb, bg_d = background_window(sc.color, sc_depth, S, r, depth_copy=False)
            s = compose_pose(
                src, v.K, v.depth_scale, v.T_cam_obj, phi,
                bg_rgb, bg_d, pool, job.symmetry, job.pose, r, out=w.slot(),
            )  # fmt: skip
            w.add(
                {
                    "rgb": s.rgb, "mask": s.mask, "depth": s.depth, "xy": s.xy, "quat": s.quat,
                    "R": s.R, "t": s.t, "K": s.K, "class_id": job.class_id,
                    "occlusion": s.occlusion, "source": (v.sequence, v.view, rot), "index": i,
                }
            )  # fmt: skip
            if report is not None and n_done % PROGRESS_EVERY == 0:
                report(n_done)
        return w.close()


@dataclass(frozen=True)
class SceneJob:
    """One segmentation shard: scenes `task.indices`, objects to paste from, backgrounds."""

    task: ShardTask
    path: Path
    seed: int
    objects: tuple[tuple[int, tuple[SourceView, ...]], ...]  # (class id, views)
    scenes: tuple[Path, ...]
    size: tuple[int, int]  # (H, W) of every scene in this dataset
    class_of: dict  # background class name -> class id in this dataset
    scene: SceneConfig
    compression: str
    attrs: dict


def write_scene_shard(
    job: SceneJob, report: Report | None = None, guard: Guard | None = None
) -> ShardInfo:
    """Make and write one segmentation shard; returns its ShardInfo. report(done) is called
    every PROGRESS_EVERY scenes; guard as in `write_shard`."""
    from enroll.devices.base import Intrinsics

    H, W = job.size
    unit = job.objects[0][1][0].depth_scale
    fields = seg_fields(H, W, job.scene.max_objects)
    t = job.task
    with ShardWriter(
        job.path, t.split, "seg", fields, len(t.indices), job.compression, job.attrs, guard
    ) as w:
        for n_done, i in enumerate(job.task.indices, 1):
            r = np.random.default_rng([job.seed, 4, int(i)])
            sc = load_scene(job.scenes[int(r.integers(len(job.scenes)))])
            label = None
            if sc.label is not None:  # the scene's own classes, renumbered for this dataset
                lut = np.zeros(int(sc.label.max()) + 1, np.uint16)
                for k, name in sc.classes.items():
                    if k < len(lut):
                        lut[k] = job.class_of.get(name, 0)
                label = lut[sc.label]
            first = job.objects[0][1][0]
            if sc.K is not None:
                K = sc.K
            else:  # a photo without intrinsics: assume the capture camera's lens
                K = Intrinsics.from_K(first.K, first.width, first.height).scaled(W, H).K
            lo, hi = job.scene.objects
            items = []
            for _ in range(int(r.integers(lo, hi + 1))):
                cid, views = job.objects[int(r.integers(len(job.objects)))]
                v = views[int(r.integers(len(views)))]
                color, depth, mask = v.load()
                if v.depth_scale != unit:
                    depth = np.clip(depth * (v.depth_scale / unit) + 0.5, 0, 65535).astype(
                        np.uint16
                    )
                items.append(Pasted(color, depth, mask, v.K, v.T_cam_obj, cid))
            row = compose_scene(
                sc.color, scene_depth_in(sc.depth, sc.depth_scale, unit), label, sc.instance,
                K, items, job.scene, r,
            )  # fmt: skip
            row["index"] = i
            w.add(row)
            if report is not None and n_done % PROGRESS_EVERY == 0:
                report(n_done)
        return w.close()


def write_job(
    job: ShardJob | SceneJob, report: Report | None = None, guard: Guard | None = None
) -> ShardInfo:
    """Write the shard of either kind of job."""
    if guard is not None:
        guard()  # a queued job of a stopped run: not even its set-up
    if isinstance(job, SceneJob):
        return write_scene_shard(job, report, guard)
    return write_shard(job, report, guard)
