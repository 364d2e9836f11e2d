"""Read enroll's HDF5 shards: random access by index, a map-style dataset, 6-D pose decoding.

    ds = PoseShards("datasets/shards/epsom_salts", split="train")
    sample = ds[17]            # dict of numpy arrays: rgb (S, S, 3) uint8, mask, depth, xy, quat, ...
    torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=4)

`PoseShards` is a plain map-style dataset (`__len__`, `__getitem__`); it never imports torch.
HDF5 files are opened lazily in each process that reads (so DataLoader workers, forked or
spawned, each get their own handles). `verify` checks a shard folder against its manifest.
The shard format is documented in datasets/README.md ("Shards").
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from enroll.errors import StorageError
from enroll.synth.writer import SCHEMA_VERSION

MANIFEST = "manifest.json"


def _load_manifest(d: Path) -> dict[str, Any]:
    try:
        m = json.loads((d / MANIFEST).read_text())
    except FileNotFoundError as e:
        raise StorageError(
            f"{d} has no {MANIFEST}: not a shard folder, or the run did not finish"
        ) from e
    except (OSError, json.JSONDecodeError) as e:
        raise StorageError(f"cannot read {d / MANIFEST}: {e}") from e
    if m.get("schema_version") != SCHEMA_VERSION:
        raise StorageError(
            f"{d / MANIFEST}: schema version {m.get('schema_version')}, this reader knows {SCHEMA_VERSION}"
        )
    if m.get("compression", "").startswith("blosc"):
        try:
            import hdf5plugin  # noqa: F401  (registers the Blosc filter with HDF5)
        except ImportError as e:
            raise StorageError(
                f"{d} is Blosc-compressed: reading it needs pip install hdf5plugin"
            ) from e
    return m


class _Shards:
    """The samples of one split of a shard folder, indexable 0..len-1.

    fields: which datasets to read per sample (default all). Each item is a dict of numpy
    arrays, plus "shard" (file name) and "row".
    """

    GROUP = ""
    KIND = ""

    def __init__(
        self, folder: Path | str, split: str = "train", fields: Sequence[str] | None = None
    ) -> None:
        self.folder = Path(folder)
        self.manifest = _load_manifest(self.folder)
        if self.manifest.get("kind") != self.KIND:
            raise StorageError(
                f"{self.folder} holds {self.manifest.get('kind')!r} shards, not {self.KIND!r}"
            )
        self.files = [s["file"] for s in self.manifest["shards"] if s["split"] == split]
        counts = [s["samples"] for s in self.manifest["shards"] if s["split"] == split]
        self._ends = np.cumsum(counts)
        self.fields = tuple(fields) if fields is not None else None
        self._handles: dict[int, h5py.File] = {}
        self._open_ds: dict[int, dict[str, h5py.Dataset]] = {}
        self._pid = -1

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def locate(self, index: int) -> tuple[int, int]:
        """(shard number in this split, row) of sample `index`."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range (0..{len(self) - 1})")
        k = int(np.searchsorted(self._ends, index, side="right"))
        return k, index - (int(self._ends[k - 1]) if k else 0)

    def _group(self, k: int) -> h5py.Group:
        if self._pid != os.getpid():  # a new process (DataLoader worker): fresh handles
            self._handles, self._open_ds, self._pid = {}, {}, os.getpid()
        f = self._handles.get(k)
        if f is None:
            f = self._handles[k] = h5py.File(self.folder / self.files[k], "r")
        return f[self.GROUP]

    def _datasets(self, k: int) -> dict[str, h5py.Dataset]:
        ds = self._open_ds.get(k) if self._pid == os.getpid() else None
        if ds is None:  # h5py's name lookups cost more than a small read: do them once
            g = self._group(k)
            names = self.fields if self.fields is not None else tuple(g.keys())
            ds = self._open_ds[k] = {n: g[n] for n in names}
        return ds

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = int(index)
        n = int(self._ends[-1]) if len(self._ends) else 0
        if 0 <= index < n:  # the common case, without locate()'s checks
            k = int(np.searchsorted(self._ends, index, side="right"))
            row = index - (int(self._ends[k - 1]) if k else 0)
        else:
            k, row = self.locate(index)
        out: dict[str, Any] = {n: d[row] for n, d in self._datasets(k).items()}
        out["shard"], out["row"] = self.files[k], row
        return out

    def attrs(self, k: int = 0) -> dict[str, Any]:
        """The attributes of shard k, JSON text decoded."""
        out = {}
        for key, v in self._group(k).attrs.items():
            if isinstance(v, str) and v[:1] in "[{":
                v = json.loads(v)
            out[key] = v.item() if isinstance(v, np.generic) else v
        return out

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles, self._open_ds = {}, {}

    def __getstate__(self) -> dict[str, Any]:  # picklable for spawned DataLoader workers
        d = dict(self.__dict__)
        d["_handles"], d["_open_ds"], d["_pid"] = {}, {}, -1
        return d


class PoseShards(_Shards):
    """Pose samples (group /pose): rgb, mask, depth, xy, quat, R, t, K, class_id, occlusion,
    source, index."""

    GROUP = "pose"
    KIND = "pose"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.crop_size = int(self.manifest["crop_size"])


class SegScenes(_Shards):
    """Segmentation scenes (group /seg): rgb, label, instance, depth, K and per pasted object
    obj_class, obj_instance, obj_R, obj_t, obj_visible, obj_mask (the first obj_count entries)."""

    GROUP = "seg"
    KIND = "seg"


def decode_pose(
    xy: np.ndarray, quat: np.ndarray, z_m: float, K_crop: np.ndarray, crop_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Lift the network's 5-D output to a 6-D pose: (R (3, 3), t (3,)) in the camera.

    xy (2,) in [-1, 1] (the origin in the crop), quat (4,) wxyz (normalised here), z_m the
    origin's depth in metres (e.g. from the depth map), K_crop (3, 3) the crop's intrinsics.
    """
    from enroll.geometry import R_from_quat
    from enroll.synth.crop import xy_to_pixel

    u, v = xy_to_pixel(xy, crop_size)
    ray = np.linalg.solve(np.asarray(K_crop, np.float64), [u, v, 1.0])
    return R_from_quat(quat), ray * float(z_m)


# ---------------------------------------------------------------- verification


@dataclass
class VerifyReport:
    folder: Path
    checked: int = 0
    samples: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify(folder: Path | str) -> VerifyReport:
    """Check every shard the manifest lists: present, size, sha256, schema (fields, shapes,
    dtypes, row counts). Problems are collected, one line each naming the shard."""
    from enroll.synth.writer import pose_fields, seg_fields

    d = Path(folder)
    m = _load_manifest(d)
    rep = VerifyReport(d)
    if m.get("kind") == "seg":
        group = "seg"
        want = seg_fields(*m["image_size"], int(m["max_objects"]))
    else:
        group = "pose"
        want = pose_fields(int(m["crop_size"]))
    per_split = {"train": 0, "val": 0}
    for s in m["shards"]:
        p = d / s["file"]
        rep.checked += 1
        if not p.exists():
            rep.problems.append(f"{s['file']}: missing")
            continue
        if p.stat().st_size != s["bytes"]:
            rep.problems.append(
                f"{s['file']}: {p.stat().st_size} bytes, the manifest says {s['bytes']} (truncated or altered)"
            )
            continue
        if _sha256(p) != s["sha256"]:
            rep.problems.append(f"{s['file']}: sha256 differs from the manifest (altered)")
            continue
        try:
            with h5py.File(p, "r") as f:
                g = f[group]
                for name, (shape, dtype) in want.items():
                    ds = g.get(name)
                    if ds is None:
                        rep.problems.append(f"{s['file']}: no /{group}/{name}")
                    elif ds.shape != (s["samples"], *shape) or ds.dtype != np.dtype(dtype):
                        rep.problems.append(
                            f"{s['file']}: /{group}/{name} is {ds.shape} {ds.dtype}, "
                            f"expected {(s['samples'], *shape)} {np.dtype(dtype)}"
                        )
                if g.attrs.get("schema_version") != SCHEMA_VERSION:
                    rep.problems.append(f"{s['file']}: schema_version attribute missing or wrong")
        except (OSError, KeyError) as e:
            rep.problems.append(f"{s['file']}: not a readable shard ({e})")
            continue
        per_split[s["split"]] = per_split.get(s["split"], 0) + s["samples"]
        rep.samples += s["samples"]
    for split, n in m.get("samples", {}).items():
        if per_split.get(split, 0) != n and not rep.problems:
            rep.problems.append(
                f"{split}: shards hold {per_split.get(split, 0)} samples, the manifest says {n}"
            )
    listed = {s["file"] for s in m["shards"]}
    for p in sorted(d.glob("*.h5")):
        if p.name not in listed:
            rep.problems.append(f"{p.name}: not listed in the manifest")
    return rep
