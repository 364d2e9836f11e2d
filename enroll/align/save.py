"""Save: alignment.json and model.ply, each written whole or not at all, by the one holder of
the object folder's writer lock (`hold`).

The app's Save button and `align --auto` both end here. model.ply is written by open3d, which
reports a full disk poorly (it returns True over a short file), so the file's size is checked
against its header before it replaces the old one (`fileio.atomic_path`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from enroll.align.state import ALIGNMENT_FILE, AlignmentState
from enroll.clouds import MODEL_FILE, Alignment, model_cloud, write_cloud
from enroll.dataset import ObjectDir
from enroll.errors import EnrollError, StorageError
from enroll.fileio import atomic_path, remove_stale_temps, writer_lock


@contextmanager
def hold(obj: ObjectDir, what: str) -> Iterator[None]:
    """The object folder's writer lock for `what` ("enroll align"): BusyError at once, naming
    the holder, while another app or run has it. The folder must exist (the lock would make it).
    Leftovers of a killed writer are removed once the lock is ours."""
    if not obj.path.is_dir():
        raise EnrollError(
            f"no object {obj.name} under {obj.root}: enroll capture --object {obj.name} first"
        )
    with writer_lock(obj.path, what):
        remove_stale_temps(obj.path)
        yield


_PLY_SIZES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


def ply_problem(path: Path, n: int) -> str | None:
    """Why `path` is not a whole binary PLY of `n` vertices (None when it is): its header must
    say n vertices, and the file must be exactly the header plus n rows. open3d reads a short
    file back with its full count (the missing rows zero), so a read-back alone cannot tell."""
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return "no PLY header"
    lines = head[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        return "not a binary PLY"
    count, row, element = None, 0, None
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1]
            if element == "vertex":
                count = int(words[2])
            elif int(words[2]) > 0:
                return f"an unexpected element {element}"
        elif words[:1] == ["property"] and element == "vertex":
            if words[1] not in _PLY_SIZES:
                return f"an unexpected property {line!r}"
            row += _PLY_SIZES[words[1]]
    if count != n:
        return f"{count} vertices, not {n}"
    size, want = path.stat().st_size, end + len(b"end_header\n") + n * row
    return None if size == want else f"{size} bytes, not {want}"


def write_model(obj: ObjectDir, alignment: Alignment) -> Path:
    """<object>/model.ply from `alignment`, or the old file kept and StorageError."""
    cloud = model_cloud(obj, alignment)
    n = len(np.asarray(cloud.points))
    path = obj.path / MODEL_FILE

    def whole(tmp: Path) -> None:
        problem = ply_problem(tmp, n)
        if problem is not None:
            raise StorageError(f"cannot write {path}: it came out short ({problem}); disk full?")

    with atomic_path(path, check=whole) as tmp:
        try:
            write_cloud(tmp, cloud)
        except StorageError as e:  # it names the temporary file; the person knows model.ply
            raise StorageError(f"cannot write {path}: open3d could not write it") from e
    return path


def save_alignment(obj: ObjectDir, state: AlignmentState) -> tuple[Path, Path]:
    """alignment.json (the state as one snapshot) and then model.ply; their paths."""
    record = state.save_record()
    return obj.path / ALIGNMENT_FILE, write_model(obj, Alignment(record.T_obj_plate))


__all__ = ["hold", "save_alignment", "write_model"]
