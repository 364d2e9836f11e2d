"""mesh.json: what an object's mesh was built from and how, and whether it is still current.

A mesh is current while the inputs it was built from are unchanged. Two digests say so:

- `alignment_digest`: sha256 of the poses (`T_obj_plate` per sequence) and the symmetry as
  alignment.json holds them (read by the one reader, `enroll.align.state.read_alignment_file`);
  any Save or `enroll align --auto` that moves a sequence or changes the symmetry changes it.
- `capture_digest`: sha256 of every complete sequence's sequence.json and cloud.ply bytes (the
  views, their angles and T_cam_table, and the fused clouds the mesh starts from).

Nothing else marks a mesh stale: comparing the digests with the files' present ones is the mark.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from typing import Any

from enroll.dataset import FORMAT_VERSION, ObjectDir, now_iso, read_json, write_json
from enroll.errors import StorageError

log = logging.getLogger(__name__)

MESH_FILE = "mesh.ply"
GLB_FILE = "mesh.glb"
RECORD_FILE = "mesh.json"

MISSING, STALE, CURRENT = "missing", "stale", "current"


@dataclass(frozen=True)
class MeshRecord:
    """mesh.json in memory.

    method: how the surface was made ("poisson"); parameters: that method's settings as used.
    faces, vertices: counts. watertight: every edge in exactly two faces; winding_consistent:
    neighbouring faces agree; volume_m3 > 0 means the winding is outward. unseen_fraction: the
    share of the surface area that no view measured depth of (closed by the surface's smooth
    extrapolation). fit_mm: distances from the fused cloud's points to the mesh (median, p95),
    the accuracy a real capture can check without truth. seconds: build time.
    """

    method: str
    parameters: dict[str, Any]
    faces: int
    vertices: int
    watertight: bool
    winding_consistent: bool
    volume_m3: float
    unseen_fraction: float
    fit_mm: dict[str, float]
    alignment_digest: str
    capture_digest: str
    seconds: float
    views: int
    built: str = field(default_factory=now_iso)
    format_version: int = FORMAT_VERSION

    @property
    def closed(self) -> bool:
        return self.watertight and self.winding_consistent and self.volume_m3 > 0

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "closed": self.closed}

    @classmethod
    def from_json(cls, d: Any, source: str = RECORD_FILE) -> MeshRecord:
        if not isinstance(d, dict):
            raise StorageError(f"{source}: expected a JSON object")
        d = {k: v for k, v in d.items() if k != "closed"}
        try:
            return cls(**d)
        except TypeError as e:
            raise StorageError(f"{source} is not a valid mesh record: {e}") from e


def _sha256_json(data: Any) -> str:
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def alignment_digest(obj: ObjectDir) -> str:
    """sha256 of alignment.json's poses and symmetry (StorageError when it is missing)."""
    from enroll.align.state import ALIGNMENT_FILE, read_alignment_file

    rec = read_alignment_file(obj.path / ALIGNMENT_FILE)
    poses = {name: T.tolist() for name, T in sorted(rec.T_obj_plate.items())}
    return _sha256_json({"T_obj_plate": poses, "symmetry": rec.symmetry.to_json()})


def capture_digest(obj: ObjectDir) -> str:
    """sha256 over the complete sequences' sequence.json and cloud.ply (when present) bytes."""
    from enroll.clouds import CLOUD_FILE

    h = hashlib.sha256()
    for seq in obj.sequences():
        for name in ("sequence.json", CLOUD_FILE):
            f = seq.path / name
            h.update(f"{seq.path.name}/{name}:".encode())
            if f.exists():
                try:
                    h.update(hashlib.sha256(f.read_bytes()).digest())
                except OSError as e:
                    raise StorageError(f"cannot read {f}: {e.strerror or e}") from e
    return h.hexdigest()


def read_record(obj: ObjectDir) -> MeshRecord | None:
    """mesh.json, or None when there is none."""
    f = obj.path / RECORD_FILE
    if not f.exists():
        return None
    return MeshRecord.from_json(read_json(f), str(f))


def write_record(obj: ObjectDir, rec: MeshRecord) -> None:
    write_json(obj.path / RECORD_FILE, rec.to_json())


def staleness(obj: ObjectDir) -> tuple[str, str]:
    """(MISSING | STALE | CURRENT, why in a few words)."""
    if not (obj.path / MESH_FILE).exists():
        return MISSING, f"{obj.path / MESH_FILE} is missing"
    try:
        rec = read_record(obj)
    except StorageError as e:
        return STALE, str(e)
    if rec is None:
        return STALE, f"{obj.path / RECORD_FILE} is missing"
    try:
        align = alignment_digest(obj)
    except StorageError:
        return STALE, "the object's alignment.json is missing or unreadable"
    if align != rec.alignment_digest:
        return STALE, "the alignment changed since it was built"
    try:
        captures = capture_digest(obj)
    except StorageError as e:  # a damaged sequence: whatever the mesh was built from is gone
        return STALE, str(e)
    if captures != rec.capture_digest:
        return STALE, "the captures or clouds changed since it was built"
    return CURRENT, "built from the present alignment and captures"


def mesh_status(obj: ObjectDir) -> str:
    """MISSING, STALE or CURRENT: whether `<object>/mesh.ply` matches the present inputs."""
    return staleness(obj)[0]
