"""The surface from the fused oriented cloud: screened Poisson reconstruction (open3d).

Poisson solves for the indicator function whose gradient matches the cloud's normals, so its
iso-surface is closed by construction: where no view measured the object (the face it rested
on in every sequence, a cavity) the surface is the smoothest continuation of what was seen.
Densities are not trimmed: trimming opens exactly those regions, and closing the holes again
would put back a smooth patch like Poisson's own. What was unseen is measured instead
(`enroll.mesh.colour`, the unseen fraction).
"""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d

log = logging.getLogger(__name__)


def poisson_surface(
    cloud: o3d.geometry.PointCloud, depth: int, scale: float, point_weight: float
) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson of an oriented cloud (object frame, metres, outward normals).

    depth: octree depth (the grid is 2^depth cells across `scale` times the cloud's extent).
    point_weight: the screening term (how strongly the surface is held to the points).
    Returns (vertices (V, 3) float64 metres, faces (F, 3) int64).
    """
    if not cloud.has_normals():
        raise ValueError("Poisson needs an oriented cloud (normals)")
    # one thread: open3d's multithreaded PoissonRecon segfaults now and then (isl-org/Open3D
    # #6828, #7229; it killed a test run here), and one thread gives the same mesh every run
    mesh, _densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=depth, scale=scale, linear_fit=False, point_weight=point_weight, n_threads=1
    )
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)
