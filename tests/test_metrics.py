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
