"""The paper's pose errors, binned by occlusion, and the BOP errors people compare with. Numpy only.

Paper (Periyasamy et al. 2018, Sec. IV):

- translation error: the distance in pixels of the crop between the predicted and the true
  object origin, |Δxy| · S/2 for the network's xy in [-1, 1] (crop side S);
- orientation error, degrees, symmetry removed in four steps: the error quaternion
  q_err = q_gt⁻¹ ⊗ q_pred; its twist Ψ about the symmetry axis (swing–twist); the rotation q'
  by −Ψ about that axis; q_err rotated by q' — the angle of what is left. For discrete
  symmetries the smallest such angle over the group's elements. `enroll.synth.labels`
  holds the one implementation (`symmetric_angle_error`); this module calls it.
- both per object and binned by occlusion: (0–10 %], (10–20 %], …, (40–50 %] (0 % in the first).

BOP (Hodaň et al., bop_toolkit `pose_error.py`): MSSD (maximum symmetry-aware surface distance),
MSPD (the same, projected, pixels) and ADD-S (mean distance to the closest model point), all
on the model's points with the pose (R (3, 3), t (3,)) taking model points into the camera.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from enroll.geometry import R_from_quat
from enroll.synth.labels import Symmetry, symmetric_angle_error

OCCLUSION_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)


# ---------------------------------------------------------------- the paper's errors


def translation_error_px(xy_pred: np.ndarray, xy_gt: np.ndarray, crop_size: int) -> np.ndarray:
    """(N,) pixels of the crop between predicted and true origins. xy: (N, 2) in the shards'
    convention (p − (S−1)/2) / (S/2), so one unit of xy is S/2 pixels."""
    d = np.asarray(xy_pred, np.float64) - np.asarray(xy_gt, np.float64)
    return np.linalg.norm(d.reshape(-1, 2), axis=1) * (crop_size / 2.0)


def orientation_error_deg(R_gt: np.ndarray, R_pred: np.ndarray, sym: Symmetry) -> np.ndarray:
    """(N,) degrees between (N, 3, 3) true and predicted rotations (R_cam_obj) with the
    object's symmetry removed (the paper's four steps, `symmetric_angle_error`)."""
    R_gt = np.asarray(R_gt, np.float64).reshape(-1, 3, 3)
    R_pred = np.asarray(R_pred, np.float64).reshape(-1, 3, 3)
    return np.rad2deg([symmetric_angle_error(a, b, sym) for a, b in zip(R_gt, R_pred)])


def quat_orientation_error_deg(
    R_gt: np.ndarray, quat_pred: np.ndarray, sym: Symmetry
) -> np.ndarray:
    """(N,) as `orientation_error_deg` for predicted (N, 4) wxyz quaternions (any norm)."""
    q = np.asarray(quat_pred, np.float64).reshape(-1, 4)
    return orientation_error_deg(R_gt, np.stack([R_from_quat(x) for x in q]), sym)


@dataclass(frozen=True)
class Bin:
    """One occlusion bin: `label` like "(10-20]", lo < occlusion ≤ hi (0 falls in the first)."""

    label: str
    lo: float
    hi: float
    count: int
    mean: float  # nan when empty
    median: float


def by_occlusion(
    errors: np.ndarray, occlusion: np.ndarray, edges: Sequence[float] = OCCLUSION_EDGES
) -> list[Bin]:
    """The errors (N,) grouped by occlusion (N,) fraction into the paper's bins; occlusions above
    the last edge are left out (the synthesizer caps them at 50 %)."""
    e = np.asarray(errors, np.float64)
    o = np.asarray(occlusion, np.float64)
    out = []
    for k in range(len(edges) - 1):
        lo, hi = edges[k], edges[k + 1]
        sel = (o > lo) & (o <= hi) if k else (o >= lo) & (o <= hi)
        v = e[sel]
        out.append(
            Bin(
                f"({lo * 100:.0f}-{hi * 100:.0f}]",
                lo,
                hi,
                int(sel.sum()),
                float(v.mean()) if len(v) else float("nan"),
                float(np.median(v)) if len(v) else float("nan"),
            )
        )
    return out


# ---------------------------------------------------------------- BOP errors


def symmetry_transforms(
    sym: Symmetry, max_step: float = 0.01, offset: np.ndarray | None = None
) -> np.ndarray:
    """(M, 4, 4) the object's symmetry transformations as bop_toolkit's
    `get_symmetry_transformations` makes them: every discrete element (identity first), each
    composed with the continuous axis discretised into ceil(π / max_step) steps (so the point
    farthest from the axis moves at most max_step · diameter between neighbours). Unlike
    bop_toolkit the continuous identity step is kept, so the exact pose always scores 0.
    `offset` (3,): a point on the continuous axis (through the origin when None), model units."""
    from enroll.geometry import rot_axis

    discrete = []
    for S in sym.discrete:
        T = np.eye(4)
        T[:3, :3] = S
        discrete.append(T)
    if sym.axis is None:
        return np.stack(discrete)
    n = int(np.ceil(np.pi / max_step))
    off = np.zeros(3) if offset is None else np.asarray(offset, np.float64)
    out = []
    for i in range(n):
        Tc = np.eye(4)
        Tc[:3, :3] = rot_axis(sym.axis, 2.0 * np.pi * i / n)
        Tc[:3, 3] = off - Tc[:3, :3] @ off
        out.extend(Tc @ Td for Td in discrete)
    return np.stack(out)


def _transform(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)


def mssd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray,
) -> float:
    """Maximum symmetry-aware surface distance (units of pts and t): min over the symmetry
    transforms (M, 4, 4) of the largest distance between corresponding model points (N, 3)."""
    p_est = _transform(R_est, t_est, pts)
    best = np.inf
    for S in syms:
        R = R_gt @ S[:3, :3]
        t = R_gt @ S[:3, 3] + np.reshape(t_gt, 3)
        best = min(best, float(np.linalg.norm(p_est - _transform(R, t, pts), axis=1).max()))
    return best


def _project(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    uvw = p @ np.asarray(K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def mspd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray,
) -> float:
    """Maximum symmetry-aware projection distance, pixels (K (3, 3) the camera's)."""
    uv_est = _project(K, _transform(R_est, t_est, pts))
    best = np.inf
    for S in syms:
        R = R_gt @ S[:3, :3]
        t = R_gt @ S[:3, 3] + np.reshape(t_gt, 3)
        uv = _project(K, _transform(R, t, pts))
        best = min(best, float(np.linalg.norm(uv_est - uv, axis=1).max()))
    return best


def add_s(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray
) -> float:
    """ADD-S (bop_toolkit's `adi`): the mean over the estimated model points of the distance
    to the closest point of the true pose's model."""
    p_gt = _transform(R_gt, t_gt, pts)
    d, _ = cKDTree(p_gt).query(_transform(R_est, t_est, pts), k=1)
    return float(np.mean(d))


def diameter(pts: np.ndarray) -> float:
    """Largest distance between two of the points (N, 3): exact on the convex hull."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    p = np.asarray(pts, np.float64)
    if len(p) > 4:
        try:
            p = p[ConvexHull(p).vertices]
        except Exception:  # degenerate (flat) clouds: all points, still exact
            pass
    return float(pdist(p).max()) if len(p) > 1 else 0.0
