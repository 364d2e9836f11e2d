"""Scores against known truth (the simulated rig's): shared by tests, benchmarks and reports."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks; 1.0 when both are empty."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def mesh_scene(mesh: trimesh.Trimesh, T_frame_mesh: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A RaycastingScene holding `mesh` placed in some frame by the (4, 4) `T_frame_mesh`."""
    tm = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.int32)),
    ).transform(T_frame_mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tm)
    return scene


def surface_distances(
    points: np.ndarray, mesh: trimesh.Trimesh, T_frame_mesh: np.ndarray
) -> np.ndarray:
    """(N,) distances in metres from (N, 3) points to the surface of `mesh` placed by
    `T_frame_mesh` in the points' frame."""
    scene = mesh_scene(mesh, T_frame_mesh)
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
