"""Composite depth agrees with the masks: in a segmentation scene an object is shown covering
another only where it lies in front of it, checked against the true meshes rendered at the
scene's poses; and a pose sample's occluders lie in front of the object they cover."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from enroll.devices.mock.objects import demo_mesh
from enroll.metrics import render_depth
from enroll.synth.scenes import Pasted, SceneConfig, compose_scene

W, H = 320, 240
K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
# render_depth samples pixel i at i + 0.5 of K; OpenCV's warps put pixel i at i
K_CV = K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]
UNIT = 1e-4  # metres per depth unit
TOL_M = 0.003  # sensor-free depth, nearest-neighbour warps: a few millimetres at steep slopes


def _view(mesh, rng: np.random.Generator, class_id: int) -> Pasted:
    """A source view of the mesh: centred, at 0.45-0.8 m, turned at random; a disk of its
    depth blanked (the sensor sees nothing there) so the depth test meets holes."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = [0.0, 0.0, rng.uniform(0.45, 0.8)]
    z = render_depth(mesh, T[:3, :3], T[:3, 3], K_CV, W, H)
    mask = z > 0
    depth = np.round(z / UNIT).astype(np.uint16)
    ys, xs = np.nonzero(mask)
    i = int(rng.integers(len(xs)))
    hole = np.zeros((H, W), np.uint8)
    cv2.circle(hole, (int(xs[i]), int(ys[i])), int(rng.integers(3, 12)), 1, -1)
    depth[hole > 0] = 0
    color = np.zeros((H, W, 3), np.uint8)
    color[mask] = rng.integers(0, 256, 3)
    return Pasted(color, depth, mask, K, T, class_id)


def _inner(z: np.ndarray) -> np.ndarray:
    """Where the true depth z (H, W) is smooth: on the surface, at least 2 pixels from its rim
    and from a jump of 10 mm within 5 x 5 pixels (a self-occlusion edge), where the warps'
    nearest-neighbour depth may come from across the edge."""
    k = np.ones((5, 5), np.uint8)
    on = cv2.erode((z > 0).astype(np.uint8), k) > 0
    zf = z.astype(np.float32)
    return on & (cv2.dilate(zf, k) - cv2.erode(zf, k) < 0.01)


@pytest.fixture(scope="module")
def meshes():
    return [demo_mesh("epsom_salts"), demo_mesh("hand_weight"), demo_mesh("reynolds_wrap")]


def test_an_object_covers_another_only_where_it_is_nearer(meshes):
    rng = np.random.default_rng(0)
    views = [_view(m, rng, c + 1) for c, m in enumerate(meshes) for _ in range(3)]
    bg = np.zeros((H, W, 3), np.uint8)
    bg_depth = np.full((H, W), int(1.5 / UNIT), np.uint16)
    config = SceneConfig(objects=(3, 4), margin_px=60)
    checked = earlier_over_later = 0
    for n in range(30):
        r = np.random.default_rng([7, n])
        items = [views[int(r.integers(len(views)))] for _ in range(int(r.integers(3, 5)))]
        s = compose_scene(bg, bg_depth, None, None, K, items, config, r)
        k_n = int(s["obj_count"])
        truth = []
        for k in range(k_n):
            mesh = meshes[int(s["obj_class"][k]) - 1]
            truth.append(render_depth(mesh, s["obj_R"][k], s["obj_t"][k], K_CV, W, H))
        for k in range(k_n):
            shown = (s["instance"] == k + 1) & _inner(truth[k])
            # where k is shown the depth is k's own (the masks and the depth agree)
            px = shown & (s["depth"] > 0)
            err = np.abs(s["depth"][px] * UNIT - truth[k][px])
            assert (err > TOL_M).mean() < 0.01 if err.size else True
            for j in range(k_n):
                if j == k:
                    continue
                # j is there too (its full silhouette), k is shown: k must be the nearer
                both = shown & (s["obj_mask"][j] > 0) & _inner(truth[j])
                if not both.any():
                    continue
                checked += int(both.sum())
                behind = truth[k][both] > truth[j][both] + TOL_M
                assert not behind.any(), (
                    f"scene {n}: instance {k + 1} shown over {j + 1} though up to "
                    f"{1000 * (truth[k][both] - truth[j][both]).max():.0f} mm behind it"
                )
                earlier_over_later += int(k < j)
            # visible fraction = shown pixels / full silhouette
            full = int((s["obj_mask"][k] > 0).sum())
            assert s["obj_visible"][k] == pytest.approx((s["instance"] == k + 1).sum() / full)
    # the scenes overlap, and in both orders: an earlier object shown over a later one is what
    # pasting in order would have hidden
    assert checked > 2000 and earlier_over_later >= 5


def _plane_view(seed: int):
    """A 640x480 view of an ellipse on a tilted plane (0.5..0.9 m in 1 mm units), (color,
    depth, mask, t) as tests/test_synth_window.py makes them."""
    Kv = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    cu, cv = rng.uniform(250, 390), rng.uniform(190, 290)
    a, b = rng.uniform(30, 70), rng.uniform(20, 60)
    mask = ((u - cu) / a) ** 2 + ((v - cv) / b) ** 2 <= 1.0
    color = np.full((480, 640, 3), 200, np.uint8)
    z0 = rng.uniform(500, 800)
    depth = z0 + rng.uniform(-0.5, 0.5) * (u - cu) + rng.uniform(-0.5, 0.5) * (v - cv)
    return Kv, color, depth.astype(np.uint16), mask, np.linalg.solve(Kv, [cu, cv, 1.0]) * z0 / 1000


def test_a_pose_samples_occluders_lie_in_front_of_the_object_they_cover():
    """Each sample composed twice from one seed, without and with occluders (their placement
    draws after the warp, so the object is the same): wherever an occluder hides the object and
    has depth, that depth is nearer than the object's there. The occluders come from scenes at
    any distance, with up to 900 mm of relief (deeper than some objects are near)."""
    from enroll.synth.compositor import PoseConfig, compose_pose
    from enroll.synth.inplane import WarpSource
    from enroll.synth.labels import NONE
    from enroll.synth.occlusion import Patch

    cfg = PoseConfig(crop=128, max_occluders=2, max_occlusion=0.5)
    hidden = 0
    for seed in range(60):
        r = np.random.default_rng(seed)
        Kv, color, depth, mask, t = _plane_view(seed)
        pats = []
        for _ in range(3):
            h, w = r.integers(20, 70, 2)
            yy, xx = np.mgrid[0:h, 0:w]
            d = r.uniform(300, 2500) + r.uniform(0, 900) * (xx / w)  # a tilted slab
            d[r.random((h, w)) < 0.1] = 0  # some pixels without depth
            pats.append(Patch(np.full((h, w, 3), 30, np.uint8), np.ones((h, w), bool),
                              d.astype(np.float32)))  # fmt: skip
        T = np.eye(4)
        T[:3, 3] = t
        bg = np.zeros((128, 128, 3), np.uint8)
        bg_d = np.full((128, 128), 3000, np.uint16)

        def sample(occluders):
            return compose_pose(WarpSource.of(color, depth, mask), Kv, 0.001, T, 0.3, bg.copy(),
                                bg_d.copy(), occluders, NONE, cfg, np.random.default_rng(seed))  # fmt: skip

        bare, occl = sample([]), sample(pats)
        over = (bare.mask > 0) & (occl.mask == 0) & (occl.depth > 0) & (bare.depth > 0)
        hidden += int(over.sum())
        assert (occl.depth[over] < bare.depth[over]).all(), f"seed {seed}"
    assert hidden > 1000
