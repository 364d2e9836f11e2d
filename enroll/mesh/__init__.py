"""The object's model: a closed, coloured triangle mesh from the captures (`enroll mesh`).

fusion and surface   enroll.mesh.surface   screened Poisson of the fused oriented cloud
closing, cleanup     enroll.mesh.closing   one watertight, outward-wound piece, face limit
colouring            enroll.mesh.colour    weighted median over the views that see a vertex
record, staleness    enroll.mesh.record    mesh.json and the digests that keep it current
building, reading    enroll.mesh.build     build_mesh, read_mesh
"""

from __future__ import annotations

from enroll.mesh.build import MeshConfig, build_mesh, read_mesh
from enroll.mesh.record import CURRENT, MISSING, STALE, MeshRecord, mesh_status

__all__ = [
    "CURRENT",
    "MISSING",
    "STALE",
    "MeshConfig",
    "MeshRecord",
    "build_mesh",
    "mesh_status",
    "read_mesh",
]
