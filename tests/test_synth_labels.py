"""Canonical labels and the symmetric error against brute force over the symmetry group."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.geometry import R_from_quat, quat_from_R, quat_mul, rot_axis
from enroll.synth.labels import (
    Symmetry,
    canonical_quat,
    canonical_rotation,
    close_group,
    swing_twist,
    symmetric_angle_error,
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)


@st.composite
def rotations(draw) -> np.ndarray:
    q = np.array([draw(unit) for _ in range(4)])
    if np.linalg.norm(q) < 0.1:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return R_from_quat(q)


@st.composite
def axes(draw) -> np.ndarray:
    a = np.array([draw(unit) for _ in range(3)])
    return a / np.linalg.norm(a) if np.linalg.norm(a) > 0.1 else np.array([0.0, 0.0, 1.0])


X2 = rot_axis([1, 0, 0], np.pi)
Z4 = rot_axis([0, 0, 1], np.pi / 2)
PHIS = np.linspace(-np.pi, np.pi, 7201)


def _orbit(R: np.ndarray, sym: Symmetry) -> np.ndarray:
    """Brute force: (M, 3, 3) R · S_k · Rot(a, φ) over the group and a fine grid of φ."""
    if sym.axis is None:
        rots = np.eye(3)[None]
    else:  # Rodrigues for every φ at once: I + sin φ [a]x + (1 - cos φ) [a]x²
        a = sym.axis
        Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        rots = (
            np.eye(3)[None]
            + np.sin(PHIS)[:, None, None] * Kx
            + (1 - np.cos(PHIS))[:, None, None] * (Kx @ Kx)
        )
    return np.einsum("ij,kjl,mln->kmin", R, sym.discrete, rots).reshape(-1, 3, 3)


def test_group_closure() -> None:
    assert len(close_group([Z4])) == 4
    assert len(close_group([Z4, X2])) == 8  # dihedral D4
    assert len(close_group([])) == 1


@settings(max_examples=60, deadline=None)
@given(rotations(), st.sampled_from(["x2", "z4", "z4x2"]))
def test_discrete_canonical_is_the_orbit_member_nearest_identity(R: np.ndarray, g: str) -> None:
    gens = {"x2": [X2], "z4": [Z4], "z4x2": [Z4, X2]}[g]
    sym = Symmetry.make(gens)
    C = canonical_rotation(R, sym)
    orbit = _orbit(R, sym)
    traces = np.trace(orbit, axis1=1, axis2=2)
    assert np.trace(C) == pytest.approx(traces.max(), abs=1e-9)
    assert np.abs(orbit - C).max(axis=(1, 2)).min() < 1e-9  # C is in the orbit


@settings(max_examples=40, deadline=None)
@given(rotations(), axes(), st.booleans())
def test_continuous_canonical_beats_a_fine_grid(R: np.ndarray, a: np.ndarray, flip: bool) -> None:
    # a half turn about an axis perpendicular to a keeps the continuous symmetry's axis
    perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    sym = Symmetry.make([rot_axis(perp, np.pi)] if flip else [], [a])
    C = canonical_rotation(R, sym)
    best = np.trace(_orbit(R, sym), axis1=1, axis2=2).max()
    assert np.trace(C) >= best - 1e-6 and np.trace(C) <= best + 1e-5  # grid step 1e-3 rad
    assert np.allclose(C.T @ C, np.eye(3), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(rotations(), angle, st.integers(0, 7))
def test_every_orbit_member_gets_the_same_label(R: np.ndarray, phi: float, k: int) -> None:
    sym = Symmetry.make([Z4, X2], [])
    S = sym.discrete[k]
    q1, q2 = canonical_quat(R, sym), canonical_quat(R @ S, sym)
    # away from ties between two group members the label is unique
    tr = sorted((np.trace(R @ G) for G in sym.discrete), reverse=True)
    if tr[0] - tr[1] > 1e-6:
        assert np.allclose(q1, q2, atol=1e-7)
    sym_c = Symmetry.make([], [[0, 0, 1]])
    assert (
        np.allclose(
            canonical_quat(R, sym_c), canonical_quat(R @ rot_axis([0, 0, 1], phi), sym_c), atol=1e-6
        )
        or abs(np.trace(R) - R[2, 2]) < 1e-6
    )  # R's own twist is ill-defined there


@settings(deadline=None)  # a loaded CI machine, not slow code
@given(rotations(), axes())
def test_swing_twist_recomposes(R: np.ndarray, a: np.ndarray) -> None:
    q = quat_from_R(R)
    swing, twist = swing_twist(q, a)
    assert np.allclose(quat_mul(swing, twist), q, atol=1e-9)
    assert abs(np.dot(twist[1:], np.cross(a, [1.0, 2.0, 3.0]))) < 1e-9  # twist lies on a
    assert abs(np.dot(swing[1:], a)) < 1e-9  # swing has nothing about a


@settings(max_examples=40, deadline=None)
@given(rotations(), rotations(), st.booleans())
def test_symmetric_error_is_the_smallest_angle_to_the_orbit(
    Rg: np.ndarray, Rp: np.ndarray, continuous: bool
) -> None:
    sym = Symmetry.make([X2], [[0, 0, 1]] if continuous else [])
    orbit = _orbit(Rg, sym)
    cos = (np.einsum("kji,ji->k", orbit, Rp) - 1) / 2  # trace(Mᵀ Rp)
    brute = float(np.arccos(np.clip(cos.max(), -1, 1)))
    assert symmetric_angle_error(Rg, Rp, sym) == pytest.approx(brute, abs=2e-3)


def test_no_symmetry_error_is_the_plain_angle() -> None:
    sym = Symmetry.make()
    R = rot_axis([1, 2, 3], 0.7)
    assert symmetric_angle_error(np.eye(3), R, sym) == pytest.approx(0.7)
    assert np.allclose(canonical_rotation(R, sym), R)


def test_two_different_axes_are_refused() -> None:
    with pytest.raises(ValueError, match="at most one"):
        Symmetry.make([], [[0, 0, 1], [1, 0, 0]])
