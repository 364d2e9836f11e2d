"""HDF5 pose shards: written whole under a unique temporary name, flushed to the disk, checked,
checksummed and renamed into place (`fileio.atomic_path`).

A file named `train-NNNNN.h5` is therefore always complete; the manifest (written last) lists
each shard's sha256. HDF5 writes through a Python file object (`_DiskFile`) rather than its own
driver: a failed write (a full disk) is recorded there and the rest of the file discarded, so
HDF5 never meets the error. Meeting it, HDF5's close fails half-way and h5py's objects of that
file crash the process (a segfault) when they are freed; this way the file closes cleanly, the
temporary file is removed and the writer raises one StorageError. The bytes are the same as
HDF5's own driver writes. Files are byte-identical for identical content: no timestamps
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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import atomic_path

# 3: /seg gained obj_px_all and obj_bbox, and its scenes compose by depth (a version-2 scene shard
# has neither, so readers refuse it and `synthesize --resume` rewrites it)
SCHEMA_VERSION = 3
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


def os_error_words(e: OSError) -> str:
    """The OS's one line for an OSError ("No space left on device"): HDF5's own messages run
    over several lines and name the temporary file."""
    if e.errno:
        return os.strerror(e.errno)
    return (e.strerror or str(e)).splitlines()[0]


class _DiskFile:
    """The file object HDF5 writes a shard through: unbuffered, every write whole (a short write
    is continued), and the first OSError kept rather than raised into HDF5 (see the module
    docstring); later writes are discarded, the file being abandoned."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "r+b", buffering=0)  # noqa: SIM115  (closed by close())
        self.error: OSError | None = None

    def write(self, b) -> int:
        m = memoryview(b).cast("B")
        n = len(m)
        if self.error is None:
            try:
                while m:
                    m = m[self._f.write(m) :]
            except OSError as e:
                self.error = e
        return n

    def truncate(self, size: int | None = None) -> int:
        if self.error is None:
            try:
                return self._f.truncate(size)
            except OSError as e:
                self.error = e
        return size if size is not None else self._f.tell()

    def read(self, n: int = -1) -> bytes:
        return self._f.read(n)

    def readinto(self, b) -> int:
        return self._f.readinto(b)

    def seek(self, pos: int, whence: int = 0) -> int:
        return self._f.seek(pos, whence)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass  # unbuffered: every write has reached the kernel (or failed) already

    def close(self) -> None:
        self._f.close()


class _Abandoned(BaseException):
    """Thrown into atomic_path to drop the temporary file of a shard that was not finished."""


class ShardWriter:
    """Write `n` rows of `fields` (name -> (row shape, dtype)) into group `group` of `path`.

    rows are added in order with `add(row)` (a mapping field -> array); `close()` flushes,
    renames the finished file into place and returns its ShardInfo. If anything fails before
    that, the temporary file is removed and `path` keeps what it held; a full disk is one
    StorageError naming `path`.

    guard: called before each row and right before the rename; it raises to stop the shard (a
    worker whose run was interrupted or whose parent died: nothing is renamed into place).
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
        guard: Callable[[], None] | None = None,
    ) -> None:
        self.path, self.split, self.n = Path(path), split, n
        self.fields = dict(fields)
        self.guard = guard
        compression_args(compression)  # an unknown name fails before a file exists
        self._done: tuple[str, int] | None = None  # (sha256, bytes) of the checked file
        # a unique temporary name (two writers never share one), _check, then the rename; no
        # fsync: the manifest's sha256 of every shard, which verify checks, catches a shard a
        # power cut tore, and fsync cost 0.4 s of wall time per 300 MB shard
        self._put = atomic_path(self.path, check=self._check, durable=False)
        self.tmp = self._put.__enter__()
        self.f = self._io = None
        try:
            self._io = _DiskFile(self.tmp)
            # no chunk cache: every chunk is written once, whole (the cache would only copy it)
            self.f = h5py.File(self._io, "w", libver="earliest", rdcc_nbytes=0)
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
            self._raise_write_error()
        except BaseException as e:
            self.abort(e)
            raise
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
        if self.guard is not None:
            self.guard()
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
        self._raise_write_error()  # a full disk stops the shard now, not after composing it all

    def _raise_write_error(self) -> None:
        if self._io is not None and self._io.error is not None:
            e = self._io.error
            raise StorageError(f"cannot write {self.path}: {os_error_words(e)}") from e

    def _check(self, tmp: Path) -> None:
        """atomic_path's last step before the rename: the file is whole and on the disk."""
        if self.guard is not None:
            self.guard()
        self._done = (sha256_file(tmp), tmp.stat().st_size)

    def close(self) -> ShardInfo:
        try:
            self._flush()
            if self._written != self.n:
                raise StorageError(f"{self.path.name}: {self._written} rows written of {self.n}")
            f, self.f = self.f, None
            f.close()
            self._raise_write_error()
            io, self._io = self._io, None
            io.close()
        except BaseException as e:
            self.abort(e)
            raise
        put, self._put = self._put, None
        put.__exit__(None, None, None)  # _check, rename; on failure the temp goes
        assert self._done is not None
        sha, size = self._done
        return ShardInfo(self.path.name, self.split, self.n, sha, size)

    def abort(self, exc: BaseException | None = None) -> None:
        """Drop the unfinished file. With `exc` an OSError (the disk), raise it as one
        StorageError naming the shard."""
        for x in (self.f, self._io):
            if x is not None:
                try:
                    x.close()
                except Exception:  # already broken: the file goes anyway
                    pass
        self.f = self._io = None
        put, self._put = self._put, None
        if put is not None:
            put.__exit__(_Abandoned, _Abandoned(), None)  # removes the temporary file
        if isinstance(exc, OSError):
            raise StorageError(f"cannot write {self.path}: {os_error_words(exc)}") from exc

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort(exc)
