"""HDF5 pose shards: written whole into `<file>.partial`, checksummed, renamed into place.

A file named `train-NNNNN.h5` is therefore always complete; the manifest (written last) lists
each shard's sha256. Files are byte-identical for identical content: no timestamps
(`track_times=False`), attributes written in one fixed order, rows in sample-index order.

Layout of a pose shard (N rows, crop S; `datasets/README.md` documents every field):

    /pose/rgb (N, S, S, 3) uint8     /pose/mask (N, S, S) uint8     /pose/depth (N, S, S) uint16
    /pose/xy (N, 2) f4   /pose/quat (N, 4) f4   /pose/R (N, 3, 3) f4   /pose/t (N, 3) f4
    /pose/K (N, 3, 3) f4   /pose/class_id (N,) i4   /pose/occlusion (N,) f4
    /pose/source (N, 3) i4   /pose/index (N,) i8

Images are chunked one sample per chunk and compressed; the small label arrays are contiguous.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from enroll.errors import InvalidInputError, StorageError

SCHEMA_VERSION = 2
COMPRESSIONS = ("none", "lzf", "gzip", "blosc-lz4", "blosc-zstd")
IMAGE_FIELDS = ("rgb", "mask", "depth", "label", "instance", "obj_mask")
COLOUR_FIELDS = ("rgb",)
BLOSC_LEVEL = 5


def pose_fields(S: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """Field -> (per-row shape, dtype) of a pose shard with crop S."""
    return {
        "rgb": ((S, S, 3), "u1"),
        "mask": ((S, S), "u1"),
        "depth": ((S, S), "<u2"),
        "xy": ((2,), "<f4"),
        "quat": ((4,), "<f4"),
        "R": ((3, 3), "<f4"),
        "t": ((3,), "<f4"),
        "K": ((3, 3), "<f4"),
        "class_id": ((), "<i4"),
        "occlusion": ((), "<f4"),
        "source": ((3,), "<i4"),
        "index": ((), "<i8"),
    }


def seg_fields(H: int, W: int, P: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """Field -> (per-row shape, dtype) of a segmentation shard: scenes H x W, up to P objects."""
    return {
        "rgb": ((H, W, 3), "u1"),
        "label": ((H, W), "<u2"),
        "instance": ((H, W), "<u2"),
        "depth": ((H, W), "<u2"),
        "K": ((3, 3), "<f4"),
        "obj_count": ((), "<i4"),
        "obj_class": ((P,), "<i4"),
        "obj_instance": ((P,), "<i4"),
        "obj_R": ((P, 3, 3), "<f4"),
        "obj_t": ((P, 3), "<f4"),
        "obj_visible": ((P,), "<f4"),
        "obj_mask": ((P, H, W), "u1"),
        "obj_px_all": ((P,), "<i4"),
        "obj_bbox": ((P, 4), "<i4"),
        "index": ((), "<i8"),
    }


def compression_args(name: str, colour: bool = False) -> dict[str, Any]:
    """h5py create_dataset keywords for a compression name in COMPRESSIONS; `colour` for the
    rgb images.

    Blosc shuffles bits of colour (its noisy low bit planes are skipped fast, the high ones
    compress: faster to write and smaller) and bytes of everything else (depth; masks and
    labels, whose bits would only cost more to read): measured, datasets/README.md,
    Compression. Blosc runs one thread: a run already writes with one process per core.
    """
    if name == "none":
        return {}
    if name == "lzf":
        return {"compression": "lzf", "shuffle": False}
    if name == "gzip":
        return {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    if name.startswith("blosc-"):
        import hdf5plugin  # a dependency of enroll: registers the Blosc filter

        B = hdf5plugin.Blosc
        shuffle = B.BITSHUFFLE if colour else B.SHUFFLE
        return dict(B(cname=name[6:], clevel=BLOSC_LEVEL, shuffle=shuffle))
    raise InvalidInputError(f"unknown compression {name!r}: use one of {', '.join(COMPRESSIONS)}")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _attr(v: Any) -> Any:
    """Attributes as HDF5 understands them: JSON text for anything structured."""
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, sort_keys=True)
    return v


@dataclass(frozen=True)
class ShardInfo:
    file: str
    split: str
    samples: int
    sha256: str
    bytes: int


class ShardWriter:
    """Write `n` rows of `fields` (name -> (row shape, dtype)) into group `group` of `path`.

    rows are added in order with `add(row)` (a mapping field -> array); `close()` flushes,
    renames the finished file into place and returns its ShardInfo. If anything fails before
    that, the partial file is removed.
    """

    BUFFER = 32  # rows per HDF5 write: one call per field per 32 rows, not per row

    def __init__(
        self,
        path: Path,
        split: str,
        group: str,
        fields: Mapping[str, tuple[tuple[int, ...], str]],
        n: int,
        compression: str,
        attrs: Mapping[str, Any],
    ) -> None:
        self.path, self.split, self.n = Path(path), split, n
        self.tmp = self.path.with_name(self.path.name + ".partial")
        self.fields = dict(fields)
        compression_args(compression)  # an unknown name fails before a file exists
        try:
            # no chunk cache: every chunk is written once, whole (the cache would only copy it)
            self.f = h5py.File(self.tmp, "w", libver="earliest", rdcc_nbytes=0)
        except OSError as e:
            raise StorageError(f"cannot create {self.tmp}: {e}") from e
        g = self.f.create_group(group)
        for k in sorted(attrs):  # one fixed order
            g.attrs[k] = _attr(attrs[k])
        self.ds = {}
        for name, (shape, dtype) in self.fields.items():
            kw: dict[str, Any] = {"track_times": False}
            if name in IMAGE_FIELDS:
                kw.update(
                    chunks=(1, *shape), **compression_args(compression, name in COLOUR_FIELDS)
                )
            self.ds[name] = g.create_dataset(name, (n, *shape), dtype=dtype, **kw)
        rows = max(1, min(self.BUFFER, n))
        self._buf = {
            k: np.empty((rows, *shape), dtype) for k, (shape, dtype) in self.fields.items()
        }
        self._rows = 0  # rows in the buffer
        self._written = 0
        self._slot: dict[str, np.ndarray] | None = None

    def slot(self) -> dict[str, np.ndarray]:
        """The buffer row the next `add` fills: field -> (row shape) array. A field written
        into it in place and passed to `add` as that same array is not copied again (a sample
        composed straight into the batch)."""
        if self._slot is None:
            if self._written + self._rows >= self.n:
                raise StorageError(f"{self.path.name}: more than {self.n} rows added")
            self._slot = {k: b[self._rows] for k, b in self._buf.items()}
        return self._slot

    def add(self, row: Mapping[str, Any]) -> None:
        if self._written + self._rows >= self.n:
            raise StorageError(f"{self.path.name}: more than {self.n} rows added")
        k, slot = self._rows, self._slot
        for name, buf in self._buf.items():
            v = row[name]
            if slot is None or v is not slot[name]:
                buf[k] = v
        self._slot = None
        self._rows += 1
        if self._rows == len(next(iter(self._buf.values()))):
            self._flush()

    def _flush(self) -> None:
        rows = self._rows
        if rows == 0:
            return
        a, b = self._written, self._written + rows
        for k, ds in self.ds.items():
            ds[a:b] = self._buf[k][:rows]
        self._written, self._rows = b, 0

    def close(self) -> ShardInfo:
        try:
            self._flush()
            if self._written != self.n:
                raise StorageError(f"{self.path.name}: {self._written} rows written of {self.n}")
            self.f.close()
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise
        return ShardInfo(
            self.path.name, self.split, self.n, sha256_file(self.path), self.path.stat().st_size
        )

    def abort(self) -> None:
        try:
            self.f.close()
        except Exception:  # already closed or broken: the file goes anyway
            pass
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
