"""Cheaper set-up, the same samples: the cached scene is the scene, and a rewritten one is
read again; scene occluder patches are the cut-outs of each instance; the per-sample
generator is the documented one."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from enroll.dataset import write_png
from enroll.synth.occlusion import cut_out, scene_patches
from enroll.synth.shard_jobs import _pose_scene


def _scene(d: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    write_png(d / "color.png", rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    write_png(d / "depth.png", rng.integers(1, 4000, (60, 80), dtype=np.uint16))
    inst = np.zeros((60, 80), np.uint16)
    inst[5:25, 10:40] = 3
    inst[30:55, 50:75] = 7
    inst[40:45, 5:9] = 7  # one instance in two pieces
    write_png(d / "instance.png", inst)
    meta = {"width": 80, "height": 60, "K": None, "depth_scale": 0.001, "classes": {}}
    (d / "scene.json").write_text(json.dumps(meta))


def test_scene_patches_are_each_instances_cut_out() -> None:
    rng = np.random.default_rng(1)
    inst = rng.integers(0, 6, (50, 70)).astype(np.uint16)
    inst[inst == 4] = 0  # an id missing in between
    inst[:, :20] = np.where(inst[:, :20] > 0, 9, 0)
    rgb = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    depth = rng.uniform(0, 900, (50, 70)).astype(np.float32)
    for d in (depth, None):
        got = scene_patches(rgb, inst, d, 30)
        want = [cut_out(rgb, inst == i, d, 30) for i in np.unique(inst) if i]
        want = [p for p in want if p is not None]
        assert len(got) == len(want) == 5
        for g, w in zip(got, want):
            for a, b in ((g.rgb, w.rgb), (g.mask, w.mask), (g.depth, w.depth)):
                assert np.array_equal(a, b)


def test_cached_scene_is_the_scene_and_a_rewritten_one_is_read_again(tmp_path: Path) -> None:
    d = tmp_path / "scene_00000"
    _scene(d, 0)
    sc, depth, patches = _pose_scene(d, 0.0005, 32)
    assert _pose_scene(d, 0.0005, 32)[0] is sc  # decoded once
    assert np.array_equal(depth, np.clip(sc.depth * 2.0 + 0.5, 0, 65535).astype(np.uint16))
    assert len(patches) == 2 and patches[0].mask.shape == (20, 30)
    _scene(d, 1)  # new content, same sizes: the file times tell
    t = (d / "color.png").stat().st_mtime_ns + 10**9
    for name in ("color.png", "depth.png", "instance.png"):
        os.utime(d / name, ns=(t, t))
    again = _pose_scene(d, 0.0005, 32)[0]
    assert again is not sc and not np.array_equal(again.color, sc.color)


def test_sample_rng_is_default_rng_of_seed_1_index() -> None:
    """A sample's generator is `default_rng([seed, 1, index])` (the documented stream)."""
    from enroll.synth.plan import sample_rng

    for seed, i in ((0, 0), (3, 17), (2**40, 3599)):
        a, b = np.random.default_rng([seed, 1, i]), sample_rng(seed, i)
        assert np.array_equal(a.random(4), b.random(4))
        assert np.array_equal(a.integers(0, 10**6, 8), b.integers(0, 10**6, 8))
