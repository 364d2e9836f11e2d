"""Symmetry-canonical orientation labels and the symmetric orientation error. Pure numpy.

A symmetry is given as plain arrays in the object frame: `discrete`, a list of (3, 3) rotations
S under which the object looks the same (identity optional; the list is closed into a group
here), and `axes`, at most one continuous symmetry axis a (3,). The orbit of a rotation R_cam_obj
is {R · S · Rot(a, φ)}; its canonical member is the one closest to the identity (largest trace):

    discrete:   k* = argmax_k trace(R · S_k)
    continuous: φ* = atan2(B, A), A = trace(M) − aᵀ M a, B = trace(M · [a]×), M = R · S_k
    both:       φ* for each S_k, the best pair kept.

Quaternions are (w, x, y, z), Hamilton convention, the rotation R(q) acting on column vectors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from enroll.geometry import quat_conj, quat_from_R, quat_mul, rot_axis, skew


@dataclass(frozen=True)
class Symmetry:
    """The symmetry group of an object, object frame.

    discrete: (K, 3, 3) the group's discrete rotations, identity first, closed under
    multiplication. axis: (3,) unit continuous symmetry axis, or None.
    """

    discrete: np.ndarray
    axis: np.ndarray | None

    @classmethod
    def make(cls, discrete: Sequence[np.ndarray] = (), axes: Sequence[np.ndarray] = ()) -> Symmetry:
        """Close `discrete` (any (3, 3) rotations) into a group; `axes`: zero or one axis."""
        if len(axes) > 1:
            a0 = _unit(axes[0])
            if any(np.linalg.norm(np.cross(a0, _unit(a))) > 1e-6 for a in axes[1:]):
                raise ValueError(
                    "two different continuous symmetry axes make every orientation alike; "
                    "give at most one continuous axis"
                )
        axis = _unit(axes[0]) if len(axes) else None
        return cls(close_group([np.asarray(S, np.float64) for S in discrete]), axis)

    @property
    def is_trivial(self) -> bool:
        return self.axis is None and len(self.discrete) == 1


NONE = Symmetry(np.eye(3)[None], None)


def _unit(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).reshape(3)
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise ValueError("a symmetry axis must not be zero")
    return a / n


def close_group(rotations: Sequence[np.ndarray], max_size: int = 120) -> np.ndarray:
    """(K, 3, 3): identity first, then `rotations` and all their products until closed."""
    group = [np.eye(3)]

    def known(R: np.ndarray) -> bool:
        return any(np.abs(R - G).max() < 1e-6 for G in group)

    frontier = [np.asarray(R, np.float64) for R in rotations]
    gens = list(frontier)
    while frontier:
        R = frontier.pop()
        if known(R):
            continue
        group.append(R)
        if len(group) > max_size:
            raise ValueError(f"the discrete symmetries generate more than {max_size} rotations")
        frontier.extend(R @ g for g in gens)
        frontier.extend(g @ R for g in gens)
    return np.stack(group)


# ---------------------------------------------------------------- quaternions


def swing_twist(q: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a (4,) unit quaternion into (swing, twist), q = swing ⊗ twist, twist about `axis`.

    When q has no component about the axis (a half turn perpendicular to it), twist = identity.
    """
    q = np.asarray(q, np.float64)
    a = _unit(axis)
    p = float(np.dot(q[1:], a))
    twist = np.array([q[0], *(p * a)])
    n = np.linalg.norm(twist)
    twist = np.array([1.0, 0.0, 0.0, 0.0]) if n < 1e-12 else twist / n
    return quat_mul(q, quat_conj(twist)), twist


# ---------------------------------------------------------------- canonical labels


def _best_about_axis(M: np.ndarray, a: np.ndarray) -> tuple[float, float]:
    """(φ*, trace(M · Rot(a, φ*))): the closed-form maximiser over φ (see the module doc)."""
    A = np.trace(M) - a @ M @ a
    B = np.trace(M @ skew(a))
    phi = float(np.arctan2(B, A))
    # trace(M Rot(a, φ)) = aᵀMa + A cos φ + B sin φ
    return phi, float(a @ M @ a + np.hypot(A, B))


def canonical_rotation(R: np.ndarray, sym: Symmetry) -> np.ndarray:
    """(3, 3): the member of R's orbit under `sym` closest to the identity (largest trace)."""
    R = np.asarray(R, np.float64)
    if sym.axis is None and len(sym.discrete) == 1:  # no symmetry: R is its own label
        return R
    best, best_tr = R, -np.inf
    for S in sym.discrete:
        M = R @ S
        if sym.axis is None:
            tr, C = float(np.trace(M)), M
        else:
            phi, tr = _best_about_axis(M, sym.axis)
            C = M @ rot_axis(sym.axis, phi)
        if tr > best_tr + 1e-12:
            best, best_tr = C, tr
    return best


def canonical_quat(R: np.ndarray, sym: Symmetry) -> np.ndarray:
    """(4,) wxyz of `canonical_rotation`, w >= 0: the pose network's orientation target."""
    return quat_from_R(canonical_rotation(R, sym))


def symmetric_angle_error(R_gt: np.ndarray, R_pred: np.ndarray, sym: Symmetry) -> float:
    """Radians between two orientations, ignoring the object's symmetries.

    q_err = q_gt⁻¹ ⊗ q_pred (object frame), each discrete S_k taken off it, the twist about the
    continuous axis removed (swing–twist); the smallest remaining rotation angle.
    """
    E = np.asarray(R_gt, np.float64).T @ np.asarray(R_pred, np.float64)
    best = np.inf
    for S in sym.discrete:
        q = quat_from_R(S.T @ E)
        if sym.axis is not None:
            q, _ = swing_twist(q, sym.axis)
        best = min(best, 2.0 * float(np.arccos(np.clip(abs(q[0]), -1.0, 1.0))))
    return best
