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


def clean(vertices: np.ndarray, faces: np.ndarray, min_share: float = 0.02) -> trimesh.Trimesh:
    """The connected pieces of (V, 3) vertices / (F, 3) faces holding at least `min_share` of
    the surface area, without degenerate or duplicate faces, non-manifold edges, or small
    holes; normals turned outward.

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
        # Pieces a small share of the surface are bubbles Poisson closed around noise; large
        # ones are the object, which may come apart where the sensor saw nothing between them
        # (a dumbbell's shiny bar)
        total = sum(p.area for p in parts)
        tm = trimesh.util.concatenate([p for p in parts if p.area >= min_share * total])
    if not tm.is_watertight:
        tm = close_holes(tm)
    trimesh.repair.fix_winding(tm)
    if tm.is_watertight and tm.volume < 0:
        tm.invert()
    return tm


def boundary_loops(mesh: trimesh.Trimesh) -> list[list[int]] | None:
    """Each hole's rim as vertex indices in the order its faces run (a -> b for a face's edge
    a -> b whose twin is missing); None when rims touch (a vertex on two rims)."""
    key = mesh.edges_sorted
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    directed = mesh.edges[counts[inverse.reshape(-1)] == 1]
    nxt: dict[int, int] = {}
    for a, b in directed.tolist():
        if a in nxt:
            return None
        nxt[a] = b
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            if v not in nxt:
                return None
            v = nxt[v]
        if v != start:
            return None
        loops.append(loop)
    return loops


def close_holes(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Each hole closed by a fan of triangles from a new vertex at its rim's centroid, wound to
    match the faces around it. Where Poisson's surface ran out of its bounding box (a cloud
    seen from one side only: a domino's black back) the rim is a cut through the box's wall."""
    loops = boundary_loops(mesh)
    if not loops:
        return mesh
    V = [np.asarray(mesh.vertices)]
    F = [np.asarray(mesh.faces)]
    n = len(mesh.vertices)
    for loop in loops:
        rim = np.array(loop)
        V.append(np.asarray(mesh.vertices)[rim].mean(axis=0, keepdims=True))
        # the rim's edge a -> b belongs to a face; the fan's triangle runs b -> a
        F.append(np.stack([np.roll(rim, -1), rim, np.full(len(rim), n)], axis=1))
        n += 1
    return trimesh.Trimesh(np.concatenate(V), np.concatenate(F), process=True)


def limit_faces(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """`mesh` with at most `max_faces` faces (quadric decimation), cleaned again."""
    if len(mesh.faces) <= max_faces:
        return mesh
    m = _o3d(mesh.vertices, mesh.faces).simplify_quadric_decimation(int(max_faces))
    return clean(np.asarray(m.vertices), np.asarray(m.triangles))


def hull(points: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of (N, 3) points: closed whatever the points, the last resort when no
    surface fitted to them closes."""
    return trimesh.convex.convex_hull(np.asarray(points, np.float64))
