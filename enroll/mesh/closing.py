"""Making a reconstructed surface a closed solid: one manifold, watertight, outward-wound piece
with at most a given number of faces (trimesh for the checks, open3d for the edits)."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
import trimesh

log = logging.getLogger(__name__)


def is_closed(mesh: trimesh.Trimesh) -> bool:
    """Watertight (every edge in exactly two faces), consistently wound, enclosing a positive
    volume (outward winding)."""
    return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)


def _o3d(vertices: np.ndarray, faces: np.ndarray) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )


def clean(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """The largest connected piece of (V, 3) vertices / (F, 3) faces, without degenerate or
    duplicate faces, non-manifold edges, or small holes; normals turned outward.

    Poisson's iso-surface is closed, but its marching can leave a non-manifold edge or a
    floating bubble where the cloud is thin; those are cut and the hole that leaves is filled.
    """
    m = _o3d(vertices, faces)
    m.remove_duplicated_vertices()
    m.remove_degenerate_triangles()
    m.remove_duplicated_triangles()
    m.remove_non_manifold_edges()
    m.remove_unreferenced_vertices()
    tm = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=True)
    parts = tm.split(only_watertight=False)
    if len(parts) > 1:
        # the object is one solid; other pieces are bubbles Poisson closed around noise
        tm = max(parts, key=lambda p: p.area)
    if not tm.is_watertight:
        trimesh.repair.fill_holes(tm)
    trimesh.repair.fix_winding(tm)
    if tm.is_watertight and tm.volume < 0:
        tm.invert()
    return tm


def limit_faces(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """`mesh` with at most `max_faces` faces (quadric decimation), cleaned again."""
    if len(mesh.faces) <= max_faces:
        return mesh
    m = _o3d(mesh.vertices, mesh.faces).simplify_quadric_decimation(int(max_faces))
    return clean(np.asarray(m.vertices), np.asarray(m.triangles))
