"""Per-vertex colour from the captured views, and which part of the surface they measured.

For each view (pose from the one formula, via `enroll.synth.source.load_source`) a vertex counts
when it is in front of the camera, inside the image and the view's mask, faces the camera (its
normal within `max_angle_deg` of the ray back to the camera), and is not hidden: a ray from the
camera to it hits the mesh no nearer than the vertex (a depth test against the mesh itself). The
colour is the per-channel median of those views' pixels weighted by the cosine of the viewing
angle: the lamp's highlight shows in a few views only, so the median passes it by, and grazing
views (blurred, mixed with the rim) weigh least. A vertex no view sees takes the colour of the
nearest one that is seen.

A vertex is *measured* when one of those views also has depth there agreeing with the vertex
within `depth_tol_m`; the area of faces with no measured vertex is the unseen fraction.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from enroll.geometry import inv_T, transform_points

log = logging.getLogger(__name__)


def weighted_median(
    index: np.ndarray, values: np.ndarray, weights: np.ndarray, n: int
) -> np.ndarray:
    """Per-group weighted median. index: (S,) group of each sample in [0, n); values: (S, C);
    weights: (S,) > 0. Returns (n, C) float64, NaN for groups with no sample.

    The median is the first value (in sorted order) at which the group's cumulative weight
    reaches half its total.
    """
    out = np.full((n, values.shape[1]), np.nan)
    if not len(index):
        return out
    total = np.bincount(index, weights, minlength=n)
    for c in range(values.shape[1]):
        order = np.lexsort((values[:, c], index))
        idx, val, w = index[order], values[order, c], weights[order]
        cum = np.cumsum(w)
        start = np.concatenate([[0.0], np.cumsum(total)[:-1]])  # cumulative weight before group
        reached = cum - start[idx] >= 0.5 * total[idx] - 1e-12
        # the first sample of each group that reaches half its weight
        first = np.full(n, -1)
        pos = np.nonzero(reached)[0][::-1]
        first[idx[pos]] = pos
        has = first >= 0
        out[has, c] = val[first[has]]
    return out


def vertex_colours(
    mesh: trimesh.Trimesh,
    views: Sequence,
    mask_erode_px: int = 2,
    max_angle_deg: float = 75.0,
    depth_tol_m: float = 0.003,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour the vertices of `mesh` (object frame, metres) from `views`.

    views: `enroll.synth.source.SourceView`s (K, width, height, depth_scale, T_cam_obj, load()).
    Returns (colours (V, 3) uint8 RGB, seen (V,) bool: some view's pixel coloured it,
    measured (V,) bool: some view also measured depth there).
    """
    V = np.asarray(mesh.vertices, np.float64)
    N = np.asarray(mesh.vertex_normals, np.float64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(V.astype(np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    cos_min = float(np.cos(np.deg2rad(max_angle_deg)))
    idx_all, rgb_all, w_all = [], [], []
    measured = np.zeros(len(V), bool)
    kernel = np.ones((2 * mask_erode_px + 1,) * 2, np.uint8) if mask_erode_px > 0 else None
    for k, view in enumerate(views):
        color, depth, mask = view.load()
        if kernel is not None:
            mask = cv2.erode(mask.astype(np.uint8), kernel, borderValue=0) > 0
        T = np.asarray(view.T_cam_obj, np.float64)
        centre = inv_T(T)[:3, 3]  # the camera in the object frame
        p = transform_points(T, V)
        z = p[:, 2]
        K = np.asarray(view.K, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K[0, 0] * p[:, 0] / z + K[0, 2])
            v = np.round(K[1, 1] * p[:, 1] / z + K[1, 2])
        ok = (z > 0) & (u >= 0) & (u < view.width) & (v >= 0) & (v < view.height)
        to_cam = centre - V
        dist = np.linalg.norm(to_cam, axis=1)
        cosang = np.einsum("ij,ij->i", N, to_cam) / np.maximum(dist, 1e-12)
        ok &= cosang > cos_min
        cand = np.nonzero(ok)[0]
        ui, vi = u[cand].astype(int), v[cand].astype(int)
        inside = mask[vi, ui]
        cand, ui, vi = cand[inside], ui[inside], vi[inside]
        if len(cand):
            dirs = -to_cam[cand] / dist[cand, None]
            rays = np.concatenate([np.broadcast_to(centre, (len(cand), 3)), dirs], axis=1)
            hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            # a vertex is its own nearest hit, give or take float32 and the triangle's tilt
            vis = hit >= dist[cand] - max(1e-4, 2e-4 * float(np.median(dist[cand])))
            cand, ui, vi = cand[vis], ui[vis], vi[vis]
            d = depth[vi, ui].astype(np.float64) * view.depth_scale
            measured[cand[(d > 0) & (np.abs(d - z[cand]) <= depth_tol_m)]] = True
            idx_all.append(cand)
            rgb_all.append(color[vi, ui].astype(np.float64))
            w_all.append(cosang[cand])
        if progress is not None:
            progress(k + 1, len(views))
    if idx_all:
        idx = np.concatenate(idx_all)
        med = weighted_median(idx, np.concatenate(rgb_all), np.concatenate(w_all), len(V))
    else:
        med = np.full((len(V), 3), np.nan)
    seen = ~np.isnan(med[:, 0])
    if seen.any() and not seen.all():
        _, near = cKDTree(V[seen]).query(V[~seen])
        med[~seen] = med[seen][near]
    elif not seen.any():
        med[:] = 128.0
    return np.clip(np.round(med), 0, 255).astype(np.uint8), seen, measured


def unseen_fraction(mesh: trimesh.Trimesh, measured: np.ndarray) -> float:
    """Share of the surface area in faces none of whose vertices was measured."""
    area = mesh.area_faces
    blind = ~measured[np.asarray(mesh.faces)].any(axis=1)
    return float(area[blind].sum() / area.sum()) if area.sum() > 0 else 1.0
