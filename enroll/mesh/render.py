"""The mesh seen from a camera: ray-cast silhouette, depth and colour (open3d RaycastingScene),
for the BOP export's amodal masks, the colour check and the report."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from enroll.geometry import inv_T


@dataclass(frozen=True)
class RenderedView:
    """hit: (H, W) bool, the mesh's full silhouette; depth: (H, W) float32 camera-z metres (0 off
    the mesh); colour: (H, W, 3) uint8 RGB interpolated from the vertex colours (0 off it)."""

    hit: np.ndarray
    depth: np.ndarray
    colour: np.ndarray


def render_view(
    mesh: trimesh.Trimesh, K: np.ndarray, width: int, height: int, T_cam_obj: np.ndarray
) -> RenderedView:
    """One pinhole ray per pixel centre. mesh: object frame, metres; K: (3, 3); T_cam_obj: (4, 4)
    (OpenCV camera: x right, y down, z forward)."""
    scene = o3d.t.geometry.RaycastingScene()
    faces = np.asarray(mesh.faces, np.int64)
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(faces.astype(np.uint32)),
    )
    K = np.asarray(K, np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_cam = np.stack(
        [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
    ).reshape(-1, 3)
    T_obj_cam = inv_T(np.asarray(T_cam_obj, np.float64))
    dirs = d_cam @ T_obj_cam[:3, :3].T  # not unit: t_hit is then the camera z
    rays = np.concatenate([np.broadcast_to(T_obj_cam[:3, 3], dirs.shape), dirs], axis=1)
    ans = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    t = ans["t_hit"].numpy().reshape(height, width)
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0.0).astype(np.float32)
    colour = np.zeros((height, width, 3), np.uint8)
    vc = getattr(mesh.visual, "vertex_colors", None)
    if hit.any() and vc is not None and len(vc) == len(mesh.vertices):
        prim = ans["primitive_ids"].numpy().reshape(height, width)[hit].astype(np.int64)
        uv = ans["primitive_uvs"].numpy().reshape(height, width, 2)[hit]
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        c = np.einsum("nk,nkc->nc", w, np.asarray(vc, np.float64)[faces[prim], :3])
        colour[hit] = np.clip(np.round(c), 0, 255).astype(np.uint8)
    return RenderedView(hit, depth, colour)


def colour_error(rendered: RenderedView, colour: np.ndarray, mask: np.ndarray) -> float:
    """Median absolute RGB error (grey levels, over channels and pixels) between the rendering and
    a captured (H, W, 3) uint8 image, inside the view's (H, W) bool mask where the mesh is hit."""
    inside = mask & rendered.hit
    if not inside.any():
        return float("nan")
    diff = np.abs(rendered.colour[inside].astype(np.int16) - colour[inside].astype(np.int16))
    return float(np.median(diff))
