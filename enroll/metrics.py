"""The paper's pose errors, binned by occlusion, and the BOP errors people compare with.

Paper (Periyasamy et al. 2018, Sec. IV):

- translation error: the distance in pixels of the crop between the predicted and the true
  object origin, |Δxy| · S/2 for the network's xy in [-1, 1] (crop side S);
- orientation error, degrees, symmetry removed in four steps: the error quaternion
  q_err = q_gt⁻¹ ⊗ q_pred; its twist Ψ about the symmetry axis (swing–twist); the rotation q'
  by −Ψ about that axis; q_err rotated by q' — the angle of what is left. For discrete
  symmetries the smallest such angle over the group's elements. `enroll.synth.labels`
  holds the one implementation (`symmetric_angle_error`); this module calls it.
- both per object and binned by occlusion: (0–10 %], (10–20 %], …, (40–50 %] (0 % in the first).

BOP (Hodaň et al., bop_toolkit `pose_error.py`), with its argument order (estimate first):
MSSD (maximum symmetry-aware surface distance), MSPD (the same, projected, pixels), ADD
(`add`), ADD-S (`add_s`, the toolkit's `adi`), the translation and rotation errors (`te`,
`re`), all on the model's points with the pose (R (3, 3), t (3,)) taking model points into
the camera; and VSD (`vsd`, visible surface discrepancy), on depth rendered from the object's
triangle mesh (open3d's ray casting, imported only there).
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
    composed with the continuous axis discretised into ceil(π / max_step) steps of 2π / n
    (so the point farthest from the axis moves at most max_step · diameter between
    neighbours), the step i = 0 (the identity) included as in the toolkit (its loop runs from
    0), so the exact pose scores 0. Each element is T_cont · T_disc, the toolkit's order.
    `offset` (3,): a point on the continuous axis (through the origin when None), model units;
    the continuous step about it is x -> R (x - offset) + offset."""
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


def add(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray
) -> float:
    """ADD (bop_toolkit's `add`, Hinterstoisser et al.): the mean distance between each model
    point (N, 3) under the estimated pose and the same point under the true pose."""
    d = _transform(R_est, t_est, pts) - _transform(R_gt, t_gt, pts)
    return float(np.linalg.norm(d, axis=1).mean())


def add_s(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray
) -> float:
    """ADD-S (bop_toolkit's `adi`): the mean over the model points (N, 3) under the true pose
    of the distance to the nearest model point under the estimated pose (the toolkit's k-d
    tree holds the estimated points and is queried with the true ones; the other way round
    differs where the model's points are unevenly spread)."""
    p_est = _transform(R_est, t_est, pts)
    d, _ = cKDTree(p_est).query(_transform(R_gt, t_gt, pts), k=1)
    return float(np.mean(d))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translation error (bop_toolkit's `te`): |t_gt − t_est|, units of t (3,)."""
    return float(np.linalg.norm(np.reshape(t_gt, 3) - np.reshape(t_est, 3)))


def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotation error (bop_toolkit's `re`), degrees: the angle of R_est · R_gt⁻¹ (3, 3), no
    symmetry removed (`orientation_error_deg` removes it)."""
    R = np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T
    c = min(1.0, max(-1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    return float(np.degrees(np.arccos(c)))


# ---------------------------------------------------------------- VSD


def render_depth(
    mesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int
) -> np.ndarray:
    """(height, width) float64 depth (z in the camera, units of the mesh and t; 0 = no
    surface) of the triangle mesh (a `trimesh.Trimesh`, object frame) under the pose (R, t),
    ray cast with open3d at the camera K (3, 3).

    Pixel (x, y) samples the ray through (x + 0.5, y + 0.5) of K, where the toolkit's OpenGL
    renderers sample it: their projection puts K's (u, v) at window coordinate (u, v), and a
    fragment is made at each pixel's centre. K's skew is ignored, as there.
    """
    import open3d as o3d

    V = np.asarray(mesh.vertices, np.float64) @ np.asarray(R, np.float64).T
    V += np.reshape(np.asarray(t, np.float64), (1, 3))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(V.astype(np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    K = np.asarray(K, np.float64)
    xs = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    ys = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    rays = np.zeros((height, width, 6), np.float32)
    rays[..., 3] = xs[None, :]
    rays[..., 4] = ys[:, None]
    rays[..., 5] = 1.0  # direction z = 1: the hit distance along it is the depth
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    hit[~np.isfinite(hit)] = 0.0
    return hit


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) distance from the camera centre of each pixel's 3-D point, from the depth (H, W)
    (bop_toolkit's `misc.depth_im_to_dist_im_fast`: pixel (x, y) at (x, y) of K; 0 stays 0)."""
    K = np.asarray(K, np.float64)
    h, w = depth.shape
    xs = (np.arange(w) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) - K[1, 2]) / K[1, 1]
    z = np.asarray(depth, np.float64)
    return z * np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)


def visible_mask_gt(
    dist_test: np.ndarray, dist_model: np.ndarray, delta: float, mode: str = "bop19"
) -> np.ndarray:
    """(H, W) bool: where the rendered model (distance image, 0 = none) is visible in the test
    distance image (bop_toolkit's `visibility.estimate_visib_mask_gt`): no farther than
    `delta` behind the test surface; "bop19" also where the test has no depth, "bop18" not."""
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    if mode == "bop19":
        return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)
    if mode == "bop18":
        return (diff <= delta) & (dist_test > 0) & (dist_model > 0)
    raise ValueError(f"unknown visibility mode {mode!r} (bop18 or bop19)")


def vsd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    delta: float,
    taus: Sequence[float],
    normalized_by_diameter: bool,
    diameter: float,
    mesh,
    cost_type: str = "step",
) -> list[float]:
    """Visible surface discrepancy (bop_toolkit's `vsd`, Hodaň et al. 2016/2018), one error
    in [0, 1] per misalignment tolerance in `taus`.

    depth_test (H, W): the test image's depth (0 = none), in the units of t and the mesh
    (a `trimesh.Trimesh` in the object frame); K (3, 3). The model is rendered at both poses
    (`render_depth`), the depths become distances (`depth_to_distance`); the true pose's
    visible mask is `visible_mask_gt` (bop19, tolerance delta), the estimate's the same
    test or (that mask and the estimate's silhouette). Over the union U of the two masks, the
    error is (Σ cost over the intersection + |U − intersection|) / |U|, with cost = 1 where
    |dist_gt − dist_est| (divided by `diameter` when normalized_by_diameter) ≥ τ ("step"), or
    min(1, that / τ) ("tlinear"); 1 for every τ when U is empty.
    """
    if cost_type not in ("step", "tlinear"):
        raise ValueError(f"unknown pixel matching cost {cost_type!r} (step or tlinear)")
    h, w = depth_test.shape
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(render_depth(mesh, R_gt, t_gt, K, w, h), K)
    dist_est = depth_to_distance(render_depth(mesh, R_est, t_est, K, w, h), K)
    visib_gt = visible_mask_gt(dist_test, dist_gt, delta)
    visib_est = visible_mask_gt(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    n_union = int(np.count_nonzero(visib_gt | visib_est))
    if n_union == 0:
        return [1.0] * len(taus)
    n_comp = n_union - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    out = []
    for tau in taus:
        costs = dists >= tau if cost_type == "step" else np.minimum(dists / tau, 1.0)
        out.append(float((np.sum(costs) + n_comp) / n_union))
    return out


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
