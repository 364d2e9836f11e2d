"""enroll.metrics: the paper's errors against brute force over the symmetry group, the occlusion
bins, and the BOP errors on point sets whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from enroll import metrics
from enroll.geometry import quat_from_R, rot_axis
from enroll.synth.crop import xy_target
from enroll.synth.labels import Symmetry

X, Y, Z = np.eye(3)

SYMMETRIES = {
    "none": Symmetry.make(),
    "z-continuous": Symmetry.make(axes=[Z]),
    "z-continuous+x2": Symmetry.make([rot_axis(X, np.pi)], [Z]),  # the hand weight
    "z4": Symmetry.make([rot_axis(Z, np.pi / 2)]),
    "tilted-continuous+2": Symmetry.make(
        [rot_axis(np.cross([1.0, 2, 3], [0.0, 0, 1]), np.pi)], [[1.0, 2, 3]]
    ),
}


def _angle_deg(R: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _rot_many(a: np.ndarray, phis: np.ndarray) -> np.ndarray:
    """(P, 3, 3) Rodrigues rotations about the unit axis a."""
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(phis)[:, None, None], np.cos(phis)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _brute_deg(R_gt: np.ndarray, R_pred: np.ndarray, sym: Symmetry) -> float:
    """min over every group element g (discrete S times Rot(a, φ) on a 0.1° grid, then refined
    on a 0.0005° grid) of the angle between R_gt · g and R_pred: the definition, without
    swing–twist."""
    best = np.inf
    for S in sym.discrete:
        if sym.axis is None:
            best = min(best, _angle_deg((R_gt @ S).T @ R_pred))
            continue
        M = (R_gt @ S).T @ R_pred  # angle of Rot(a, φ)ᵀ M over φ

        def traces(phis):
            return np.einsum("pji,ji->p", _rot_many(sym.axis, phis), M)  # trace(Rᵀ M)

        phis = np.linspace(-np.pi, np.pi, 3601)
        p0 = phis[int(np.argmax(traces(phis)))]
        fine = np.linspace(p0 - 2e-3, p0 + 2e-3, 401)
        tr = float(traces(fine).max())
        best = min(best, float(np.rad2deg(np.arccos(np.clip((tr - 1) / 2, -1, 1)))))
    return best


rotations = st.integers(0, 2**31 - 1).map(lambda s: Rotation.random(random_state=s).as_matrix())


@settings(max_examples=25, deadline=None)
@given(R_gt=rotations, R_pred=rotations, name=st.sampled_from(sorted(SYMMETRIES)))
def test_orientation_error_is_the_minimum_over_the_group(R_gt, R_pred, name):
    sym = SYMMETRIES[name]
    got = metrics.orientation_error_deg(R_gt[None], R_pred[None], sym)[0]
    assert got == pytest.approx(_brute_deg(R_gt, R_pred, sym), abs=2e-3)


@settings(max_examples=25, deadline=None)
@given(
    R_gt=rotations,
    name=st.sampled_from(sorted(SYMMETRIES)),
    k=st.integers(0, 7),
    phi=st.floats(-np.pi, np.pi),
    small=st.floats(0.0, 20.0),
)
def test_a_symmetric_pose_plus_a_small_error_scores_the_small_error(R_gt, name, k, phi, small):
    """R_pred = R_gt · S_k · Rot(a, φ) · Rot(b, ε) with b ⟂ a: the error is ε, whatever S_k, φ."""
    sym = SYMMETRIES[name]
    S = sym.discrete[k % len(sym.discrete)]
    a = sym.axis if sym.axis is not None else Z
    b = np.cross(a, [0.3, -0.5, 0.8])
    b /= np.linalg.norm(b)
    twist = rot_axis(sym.axis, phi) if sym.axis is not None else np.eye(3)
    R_pred = R_gt @ S @ twist @ rot_axis(b, np.deg2rad(small))
    got = metrics.orientation_error_deg(R_gt[None], R_pred[None], sym)[0]
    # a smaller error is possible only through another element; never a larger one
    assert got <= small + 1e-5  # arccos near 1: ~1e-6 degrees of noise
    if small < 10 and name != "z4":  # far from every other element's neighbourhood
        assert got == pytest.approx(small, abs=1e-5)


def test_without_symmetry_the_error_is_the_plain_angle_and_quats_agree():
    rng = np.random.default_rng(0)
    R_gt = Rotation.random(50, random_state=1).as_matrix()
    R_pred = Rotation.random(50, random_state=2).as_matrix()
    plain = [_angle_deg(a.T @ b) for a, b in zip(R_gt, R_pred)]
    np.testing.assert_allclose(
        metrics.orientation_error_deg(R_gt, R_pred, SYMMETRIES["none"]), plain, atol=1e-6
    )
    q = np.stack([quat_from_R(R) for R in R_pred]) * rng.uniform(0.5, 2.0, (50, 1))  # any norm
    q[::2] *= -1  # either sign
    np.testing.assert_allclose(
        metrics.quat_orientation_error_deg(R_gt, q, SYMMETRIES["none"]), plain, atol=1e-6
    )


def test_translation_error_is_in_pixels_of_the_crop():
    S = 320
    p_gt = np.array([[159.5, 159.5], [10.0, 300.0]])
    p_pred = p_gt + np.array([[3.0, 4.0], [-6.0, 8.0]])
    xy_gt = np.stack([xy_target(p, S) for p in p_gt])
    xy_pred = np.stack([xy_target(p, S) for p in p_pred])
    np.testing.assert_allclose(
        metrics.translation_error_px(xy_pred, xy_gt, S), [5.0, 10.0], rtol=1e-5
    )


def test_occlusion_bins_follow_the_paper():
    occ = np.array([0.0, 0.05, 0.1, 0.1001, 0.25, 0.3, 0.45, 0.5, 0.55])
    err = np.arange(len(occ), dtype=float)
    bins = metrics.by_occlusion(err, occ)
    assert [b.label for b in bins] == ["(0-10]", "(10-20]", "(20-30]", "(30-40]", "(40-50]"]
    assert [b.count for b in bins] == [3, 1, 2, 0, 2]  # 0.55 is beyond the paper's range
    assert bins[0].mean == pytest.approx(1.0)  # 0, 0.05 and 0.1 (the upper edge is closed)
    assert bins[2].mean == pytest.approx(4.5)
    assert np.isnan(bins[3].mean)


# ---------------------------------------------------------------- BOP errors


def _cylinder(n: int = 4000, r: float = 30.0, h: float = 80.0) -> np.ndarray:
    """Points on a closed cylinder about z (mm), dense enough for ADD-S to see it round."""
    rng = np.random.default_rng(3)
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-h / 2, h / 2, n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def test_mssd_and_mspd_vanish_on_symmetric_poses_and_measure_a_shift():
    pts = _cylinder()
    sym = SYMMETRIES["z-continuous+x2"]
    syms = metrics.symmetry_transforms(sym, max_step=0.01)
    assert len(syms) == 2 * int(np.ceil(np.pi / 0.01))
    R_gt = Rotation.random(random_state=5).as_matrix()
    t_gt = np.array([10.0, -20.0, 600.0])
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    # a flip and a turn about the axis: looks the same, so 0 (up to the discretisation step)
    R_sym = R_gt @ rot_axis(X, np.pi) @ rot_axis(Z, 1.234)
    step_mm = 30.0 * 2 * np.pi / len(syms) * 2  # chord of one step at the rim
    assert metrics.mssd(R_sym, t_gt, R_gt, t_gt, pts, syms) < step_mm
    assert metrics.mspd(R_sym, t_gt, R_gt, t_gt, K, pts, syms) < step_mm * 600 / 560
    # a pure shift d: every point moves by |d|
    d = np.array([3.0, 0.0, 4.0])
    assert metrics.mssd(R_gt, t_gt + d, R_gt, t_gt, pts, syms) == pytest.approx(5.0)
    # without the symmetry a turn about the axis is seen: the rim moves by the chord
    none = metrics.symmetry_transforms(SYMMETRIES["none"])
    R_turn = R_gt @ rot_axis(Z, np.pi / 3)
    assert metrics.mssd(R_turn, t_gt, R_gt, t_gt, pts, none) == pytest.approx(
        2 * 30.0 * np.sin(np.pi / 6), rel=1e-3
    )


def test_mssd_with_discrete_symmetry_equals_brute_force():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(300, 3)) * [40, 20, 10]
    sym = SYMMETRIES["z4"]
    syms = metrics.symmetry_transforms(sym)
    R_gt, R_est = Rotation.random(2, random_state=8).as_matrix()
    t_gt, t_est = np.array([0, 0, 500.0]), np.array([5, -3, 510.0])
    brute = min(
        np.linalg.norm((pts @ R_est.T + t_est) - (pts @ (R_gt @ S).T + t_gt), axis=1).max()
        for S in sym.discrete
    )
    assert metrics.mssd(R_est, t_est, R_gt, t_gt, pts, syms) == pytest.approx(brute)


def test_add_s_ignores_a_turn_about_the_axis_of_a_round_object():
    pts = _cylinder()
    R_gt = Rotation.random(random_state=9).as_matrix()
    t = np.array([0.0, 0.0, 700.0])
    turned = metrics.add_s(R_gt @ rot_axis(Z, 0.9), t, R_gt, t, pts)
    tilted = metrics.add_s(R_gt @ rot_axis(X, 0.3), t, R_gt, t, pts)
    assert turned < 2.0  # mean point spacing of 4000 points on this cylinder is ~1.5 mm
    assert tilted > 3 * turned
    assert metrics.add_s(R_gt, t + [0, 0, 2.0], R_gt, t, pts) <= 2.0 + 1e-9


def test_diameter_is_the_largest_pairwise_distance():
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(500, 3)) * [50, 20, 5]
    assert metrics.diameter(pts) == pytest.approx(pdist(pts).max())


# ---------------------------------------------------------------- against the toolkit's definitions
# Each expected value below is worked out by hand from bop_toolkit's pose_error.py, misc.py and
# visibility.py (the derivation in the comments), not by calling enroll.


def test_mspd_is_the_largest_projected_distance_not_the_mean():
    # points (0,0,0) and (100,0,0) mm at t = (0,0,1000), f = 1000: the first stays at (320, 240),
    # the second goes from (420, 240) to (320, 340) under Rz(90°): distances 0 and 100·√2
    pts = np.array([[0.0, 0, 0], [100.0, 0, 0]])
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    t = np.array([0.0, 0, 1000])
    none = metrics.symmetry_transforms(SYMMETRIES["none"])
    got = metrics.mspd(rot_axis(Z, np.pi / 2), t, np.eye(3), t, K, pts, none)
    assert got == pytest.approx(141.42135623730951, rel=1e-12)  # a mean would be 70.71


def test_mssd_rotates_the_symmetry_offset_by_the_true_rotation():
    # S: a half turn about z through (5, 0, 0): R_s = diag(-1, -1, 1), t_s = (10, 0, 0); it swaps
    # the model points (0,0,0) and (10,0,0). R_gt = Rz(90°), t_gt = (0, 0, 100). The estimate is
    # the true pose composed with S, then moved 3 mm along z: R_est = R_gt R_s,
    # t_est = R_gt t_s + t_gt + (0, 0, 3) = (0, 10, 103). The toolkit's gt-sym pose
    # (R_gt R_s, R_gt t_s + t_gt) lands 3 mm from it: MSSD = 3. (t_s + t_gt, unrotated, would
    # put every point √(10² + 10² + 3²) away, and the identity 10.44 mm.)
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    S = np.eye(4)
    S[:3, :3] = np.diag([-1.0, -1, 1])
    S[:3, 3] = [10.0, 0, 0]
    syms = np.stack([np.eye(4), S])
    R_gt = rot_axis(Z, np.pi / 2)
    R_est = R_gt @ S[:3, :3]
    got = metrics.mssd(R_est, np.array([0.0, 10, 103]), R_gt, np.array([0.0, 0, 100]), pts, syms)
    assert got == pytest.approx(3.0, abs=1e-12)


def test_a_continuous_axis_through_an_offset_point():
    # four points on a circle of radius 10 about the vertical axis through (20, 0, 0); max_step
    # π/4 gives ceil(π / (π/4)) = 4 steps of 90° (the first the identity): the toolkit's
    # t = -R·offset + offset. The estimate is the true pose turned 90° about that axis and
    # shifted 2 mm along the camera's x: each point lands on a neighbour's true place + 2 mm,
    # so MSSD = 2 (about an axis through the origin the points would move ~28 mm).
    th = np.arange(4) * np.pi / 2
    pts = np.stack([20 + 10 * np.cos(th), 10 * np.sin(th), np.zeros(4)], 1)
    off = np.array([20.0, 0, 0])
    syms = metrics.symmetry_transforms(Symmetry.make(axes=[Z]), max_step=np.pi / 4, offset=off)
    assert len(syms) == 4
    np.testing.assert_allclose(syms[0], np.eye(4), atol=1e-15)  # the identity step is kept
    R_gt = rot_axis(X, 0.4)
    t_gt = np.array([5.0, -5, 400])
    Rz = rot_axis(Z, np.pi / 2)
    R_est = R_gt @ Rz
    t_est = R_gt @ (off - Rz @ off) + t_gt + [2.0, 0, 0]
    assert metrics.mssd(R_est, t_est, R_gt, t_gt, pts, syms) == pytest.approx(2.0, abs=1e-9)


# A = (0,0,0), B = (4,0,0), C = (0,3,0) turned by Rz(90°) to A' = A, B' = (0,4,0), C' = (-3,0,0)
_ABC = np.array([[0.0, 0, 0], [4.0, 0, 0], [0.0, 3, 0]])


def test_add_s_averages_over_the_true_points_the_nearest_estimated_one():
    # adi: nearest estimated point to each true point: A -> A' 0, B -> A' 4, C -> B' 1: 5/3.
    # (Over the estimated points instead: A' -> A 0, B' -> C 1, C' -> A 3: 4/3.)
    got = metrics.add_s(rot_axis(Z, np.pi / 2), np.zeros(3), np.eye(3), np.zeros(3), _ABC)
    assert got == pytest.approx(5.0 / 3.0, rel=1e-12)


def test_add_te_re_are_the_toolkits():
    # add: |A - A'| = 0, |B - B'| = 4√2, |C - C'| = 3√2: mean 7√2 / 3
    Rz = rot_axis(Z, np.pi / 2)
    assert metrics.add(Rz, np.zeros(3), np.eye(3), np.zeros(3), _ABC) == pytest.approx(
        7 * np.sqrt(2) / 3, rel=1e-12
    )
    assert metrics.add(np.eye(3), [3.0, 4, 0], np.eye(3), np.zeros(3), _ABC) == pytest.approx(5.0)
    assert metrics.te(np.array([1.0, 2, 3]), np.array([4.0, 6, 3])) == pytest.approx(5.0)
    assert metrics.re(rot_axis(X, 0.3) @ Rz, rot_axis(X, 0.3)) == pytest.approx(90.0, abs=1e-9)
    assert metrics.re(np.eye(3), np.eye(3)) == 0.0


# VSD on a rendered 100 mm cube (f = 600, cx = 320, cy = 240, 640 x 480). The toolkit's OpenGL
# renderer samples pixel i at i + 0.5 of K. True pose: centre (0, 0, 1000), front face at
# z = 950, half-width 50·600/950 = 31.579 px: columns with 288.42 <= i + 0.5 <= 351.58, i.e.
# 288..351, rows 208..271 (64 x 64). Estimate: centre (10, 0, 1008), front face z = 958,
# half-width 31.315 px about u = 320 + 10·600/958 = 326.263: columns 295..357, rows 209..270.
# Test depth: an occluder at 800 mm over columns 0..319 (no depth, 0, there in rows 208..239),
# the true cube's face at 950 on columns 320..351, rows 208..271, a wall at 1500 elsewhere.
# visib_gt (delta 15, bop19): cols 320..351 x rows 208..271 (2048) + the no-depth cols
# 288..319 x rows 208..239 (1024) = 3072. visib_est: cols 320..351 x rows 209..270 (8 mm
# behind the face: 1984) + cols 352..357 (before the wall: 6 x 62 = 372) + no depth cols
# 295..319 x rows 209..239 (775) = 3131; (visib_gt & est) adds none. Intersection 1984 + 775
# = 2759, union 3072 + 3131 - 2759 = 3444. On the intersection |dist_gt - dist_est| =
# 8 mm x sqrt(1 + x'^2 + y'^2), 8.000..8.022: tau 5 -> every pixel costs 1 -> (2759 + 685) /
# 3444 = 1; tau 10 -> none does -> 685 / 3444.
_VSD_K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])


def _vsd_case():
    trimesh = pytest.importorskip("trimesh")
    depth = np.full((480, 640), 1500.0)
    depth[208:272, 320:352] = 950.0
    depth[:, :320] = 800.0
    depth[208:240, :320] = 0.0
    return trimesh.creation.box(extents=(100.0, 100.0, 100.0)), depth


def test_vsd_equals_the_toolkits_on_a_rendered_cube():
    mesh, depth = _vsd_case()
    t_gt, t_est = np.array([0.0, 0, 1000]), np.array([10.0, 0, 1008])
    R = rot_axis(Z, np.pi / 2)  # a quarter turn of a cube about the view axis: the same picture
    args = (R, t_est, np.eye(3), t_gt, depth, _VSD_K, 15.0)
    np.testing.assert_allclose(
        metrics.vsd(*args, [5.0, 10.0], False, 1.0, mesh), [1.0, 685 / 3444], atol=1e-9
    )
    diam = 100 * np.sqrt(3)  # 8.0..8.022 / 173.2 = 0.0462..0.0463
    np.testing.assert_allclose(
        metrics.vsd(*args, [0.04, 0.05], True, diam, mesh), [1.0, 685 / 3444], atol=1e-9
    )
    # tlinear, tau 16: cost 8 s / 16 = 0.5 s with s in [1, 1.0027] on the 2759 pixels
    (e,) = metrics.vsd(*args, [16.0], False, 1.0, mesh, cost_type="tlinear")
    assert e == pytest.approx((0.5 * 2759 + 685) / 3444, abs=2e-3)
    # an estimate 30 mm deeper (centre (0, 0, 1030), face 980, columns and rows 289..350 and
    # 209..270) is hidden behind the test's face (30 > delta) but counts as visible where the
    # true pose is (the toolkit's visib_est | (visib_gt & est)): cols 320..350 x rows 209..270
    # (1922) + its no-depth part, cols 289..319 x rows 209..239 (961) = 2883, all inside
    # visib_gt (3072). dists 30.00..30.08: tau 40 -> (3072 - 2883) / 3072
    deep = metrics.vsd(np.eye(3), [0.0, 0, 1030], *args[2:], [20.0, 40.0], False, 1.0, mesh)
    np.testing.assert_allclose(deep, [1.0, 189 / 3072], atol=1e-9)
    # the true pose against itself on this depth: nothing differs -> 0
    assert metrics.vsd(np.eye(3), t_gt, *args[2:], [5.0], False, 1.0, mesh) == [0.0]
    # behind the camera: nothing rendered, the toolkit's 1 for every tau
    away = np.array([0.0, 0, -1000])
    assert metrics.vsd(np.eye(3), away, np.eye(3), away, depth, _VSD_K, 15.0, [5.0, 9.0],
                       False, 1.0, mesh) == [1.0, 1.0]  # fmt: skip


def test_render_depth_samples_pixel_centres():
    mesh, _ = _vsd_case()
    d = metrics.render_depth(mesh, np.eye(3), np.array([0.0, 0, 1000]), _VSD_K, 640, 480)
    ys, xs = np.nonzero(d)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (288, 351, 208, 271)
    np.testing.assert_allclose(d[d > 0], 950.0, atol=1e-3)
