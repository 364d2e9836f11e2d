"""`enroll mesh`: build `<object>/mesh.ply`, `mesh.glb` and `mesh.json`, and read them back.

The steps: the fused oriented cloud of every aligned sequence in the object frame
(`enroll.clouds.model_cloud`: each sequence's cloud.ply moved by its T_obj_plate) -> screened
Poisson (`surface`) -> one closed piece of at most `max_faces` faces (`closing`) -> per-vertex
colour from the views, posed by the one formula (`colour`) -> the files, written whole under the
object folder's writer lock, mesh.json last (it is what makes the mesh current).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from enroll.dataset import ObjectDir
from enroll.errors import EnrollError, StorageError
from enroll.fileio import atomic_path, remove_stale_temps, writer_lock
from enroll.mesh.closing import clean, hull, is_closed, limit_faces
from enroll.mesh.colour import unseen_fraction, vertex_colours
from enroll.mesh.quality import distances_to
from enroll.mesh.record import (
    CURRENT,
    GLB_FILE,
    MESH_FILE,
    MeshRecord,
    alignment_digest,
    capture_digest,
    staleness,
    write_record,
)
from enroll.mesh.surface import poisson_surface

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class MeshConfig:
    """How the mesh is made.

    poisson_depth: octree depth (grid 2^depth across 1.1x the object; 7 gives ~0.9 mm cells on a
    10 cm object, finer than the 2 mm fused cloud it fits). If that surface does not come out
    closed the next coarser depth is tried, down to `min_depth`. point_weight: Poisson's
    screening. max_faces: decimated to at most this. Colour: see `enroll.mesh.colour`.
    """

    poisson_depth: int = 7
    min_depth: int = 5
    poisson_scale: float = 1.1
    point_weight: float = 2.0
    max_faces: int = 100_000
    mask_erode_px: int = 2
    max_view_angle_deg: float = 75.0
    depth_tol_m: float = 0.003

    def __post_init__(self) -> None:
        if not 4 <= self.min_depth <= self.poisson_depth <= 12:
            raise EnrollError("Poisson depth must satisfy 4 <= min_depth <= poisson_depth <= 12")
        if self.max_faces < 100:
            raise EnrollError("max_faces must be at least 100")


def _closed_surface(cloud, config: MeshConfig) -> tuple[trimesh.Trimesh, str, int]:
    """(mesh, method, Poisson depth used; 0 for the hull)."""
    for depth in range(config.poisson_depth, config.min_depth - 1, -1):
        v, f = poisson_surface(cloud, depth, config.poisson_scale, config.point_weight)
        mesh = limit_faces(clean(v, f), config.max_faces)
        if is_closed(mesh):
            return mesh, "poisson", depth
        log.info("Poisson at depth %d is not closed; trying %d", depth, depth - 1)
    # A closed model is the contract (renderers, BOP's tools): a hull says less, and says so
    log.warning("no Poisson depth gave a closed surface: using the cloud's convex hull")
    return hull(np.asarray(cloud.points)), "convex_hull", 0


def build_mesh(
    obj: ObjectDir, config: MeshConfig = MeshConfig(), progress: Progress | None = None
) -> MeshRecord:
    """Build and write the object's mesh (see the module doc); returns what mesh.json records.

    progress(step, done, total). Raises EnrollError when the object is not enrolled, has no
    captures, is not aligned, or a file cannot be written.
    """
    from enroll.clouds import model_cloud
    from enroll.synth.source import load_source

    t0 = time.perf_counter()
    if not obj.path.is_dir() or obj.record() is None:
        raise EnrollError(
            f"{obj.name} is not enrolled under {obj.root}: "
            f"capture it first (enroll capture --object {obj.name})"
        )
    with writer_lock(obj.path, "enroll mesh"):
        remove_stale_temps(obj.path)
        src = load_source(obj.root, obj.name)  # refuses no captures / not calibrated / not aligned
        align_d, capture_d = alignment_digest(obj), capture_digest(obj)
        if progress:
            progress("fusing", 0, 1)
        cloud = model_cloud(obj)
        if progress:
            progress("surface", 0, 1)
        mesh, method, depth = _closed_surface(cloud, config)
        colours, _seen, measured = vertex_colours(
            mesh,
            src.views,
            config.mask_erode_px,
            config.max_view_angle_deg,
            config.depth_tol_m,
            progress=None if progress is None else (lambda d, n: progress("colour", d, n)),
        )
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours)
        fit = distances_to(np.asarray(cloud.points), mesh) * 1e3
        rec = MeshRecord(
            method=method,
            parameters={**asdict(config), "depth_used": depth},
            faces=int(len(mesh.faces)),
            vertices=int(len(mesh.vertices)),
            watertight=bool(mesh.is_watertight),
            winding_consistent=bool(mesh.is_winding_consistent),
            volume_m3=float(mesh.volume),
            unseen_fraction=unseen_fraction(mesh, measured),
            fit_mm={"median": float(np.median(fit)), "p95": float(np.percentile(fit, 95))},
            alignment_digest=align_d,
            capture_digest=capture_d,
            seconds=0.0,
            views=len(src.views),
        )
        _write_mesh(obj.path / MESH_FILE, mesh, "ply")
        _write_mesh(obj.path / GLB_FILE, mesh, "glb")
        rec = MeshRecord(**{**asdict(rec), "seconds": round(time.perf_counter() - t0, 2)})
        write_record(obj, rec)
    log.info("%s: %d faces, closed %s, %.1f s", obj.name, rec.faces, rec.closed, rec.seconds)
    return rec


def _write_mesh(path: Path, mesh: trimesh.Trimesh, file_type: str) -> None:
    def check(tmp: Path) -> None:
        back = _load(tmp, file_type)
        if len(back.faces) != len(mesh.faces):
            raise StorageError(
                f"{path} read back with {len(back.faces)} of {len(mesh.faces)} faces"
            )

    with atomic_path(path, check=check) as tmp:
        mesh.export(str(tmp), file_type=file_type)


def _load(path: Path, file_type: str) -> trimesh.Trimesh:
    try:
        m = trimesh.load(str(path), file_type=file_type, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for a damaged file
        raise StorageError(f"cannot read a mesh from {path}: {e}") from e
    if not isinstance(m, trimesh.Trimesh):
        raise StorageError(f"cannot read a mesh from {path}")
    return m


def read_mesh(obj: ObjectDir) -> trimesh.Trimesh:
    """The object's current mesh (object frame, metres, vertex colours); StorageError in one
    line naming `enroll mesh --object NAME` when it is missing or stale."""
    state, why = staleness(obj)
    if state != CURRENT:
        raise StorageError(
            f"the mesh of {obj.name} is {state} ({why}): run enroll mesh --object {obj.name}"
        )
    return _load(obj.path / MESH_FILE, "ply")
