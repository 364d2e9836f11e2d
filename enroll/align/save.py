"""Save: alignment.json and model.ply, each written whole or not at all, by the one holder of
the object folder's writer lock (`hold`).

The app's Save button and `align --auto` both end here. model.ply is written by open3d, which
reports a full disk poorly (a short file, or only False), so the file is read back and its point
count checked before it replaces the old one (`fileio.atomic_path`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from enroll.align.state import ALIGNMENT_FILE, AlignmentState
from enroll.clouds import MODEL_FILE, Alignment, model_cloud, read_cloud, write_cloud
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


def write_model(obj: ObjectDir, alignment: Alignment) -> Path:
    """<object>/model.ply from `alignment`, or the old file kept and StorageError."""
    cloud = model_cloud(obj, alignment)
    n = len(np.asarray(cloud.points))
    path = obj.path / MODEL_FILE

    def reads_back(tmp: Path) -> None:
        try:
            m = len(np.asarray(read_cloud(tmp).points))
        except StorageError as e:
            raise StorageError(f"cannot write {path}: it does not read back ({e})") from e
        if m != n:
            raise StorageError(f"cannot write {path}: {m} of its {n} points read back")

    with atomic_path(path, check=reads_back) as tmp:
        write_cloud(tmp, cloud)
    return path


def save_alignment(obj: ObjectDir, state: AlignmentState) -> tuple[Path, Path]:
    """alignment.json (the state as one snapshot) and then model.ply; their paths."""
    record = state.save_record()
    return obj.path / ALIGNMENT_FILE, write_model(obj, Alignment(record.T_obj_plate))


__all__ = ["hold", "save_alignment", "write_model"]
