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


def _whole(v: Any, least: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= least


def _bad_entry(e: Any) -> str | None:
    """What is wrong with one entry of a manifest's `shards` list (None: nothing)."""
    if not isinstance(e, dict):
        return f"is {json.dumps(e)}, not a shard entry"
    f = e.get("file")
    if not isinstance(f, str) or not f:
        return "has no file name"
    if f != Path(f).name or f in (".", "..") or "\\" in f:
        return f"names {f!r}: a shard must be a file in the folder itself (no path, no ..)"
    if e.get("split") not in ("train", "val"):
        return f"({f}) has split {e.get('split')!r}, not train or val"
    if not _whole(e.get("samples")) or not _whole(e.get("bytes")):
        return f"({f}) needs whole numbers for samples and bytes"
    sha = e.get("sha256")
    if not isinstance(sha, str) or len(sha) != 64:
        return f"({f}) has no sha256"
    return None


def _manifest_problem(m: Any) -> str | None:
    """The first thing that makes a manifest unusable (None: it can be read)."""
    if not isinstance(m, dict):
        return "not a JSON object"
    if m.get("schema_version") != SCHEMA_VERSION:
        return f"schema version {m.get('schema_version')}, this reader knows {SCHEMA_VERSION}"
    kind = m.get("kind")
    if kind == "pose":
        if not _whole(m.get("crop_size"), 1):
            return f"crop_size is {json.dumps(m.get('crop_size'))}, not a positive whole number"
    elif kind == "seg":
        size = m.get("image_size")
        if not (isinstance(size, list) and len(size) == 2 and all(_whole(v, 1) for v in size)):
            return f"image_size is {json.dumps(size)}, not [height, width]"
        if not _whole(m.get("max_objects"), 1):
            return f"max_objects is {json.dumps(m.get('max_objects'))}, not a positive whole number"
    else:
        return f'kind is {json.dumps(kind)}, not "pose" or "seg"'
    if not isinstance(m.get("compression", ""), str):
        return "compression is not a name"
    shards = m.get("shards")
    if not isinstance(shards, list):
        return "no list of shards"
    seen = set()
    for k, e in enumerate(shards):
        bad = _bad_entry(e)
        if bad is not None:
            return f"shards[{k}] {bad}"
        if e["file"] in seen:
            return f"shards[{k}]: {e['file']} is listed twice"
        seen.add(e["file"])
    samples = m.get("samples", {})
    if not isinstance(samples, dict) or not all(_whole(v) for v in samples.values()):
        return "samples is not a count per split"
    return None


def read_manifest(d: Path | str) -> dict[str, Any]:
    """A shard folder's manifest.json, checked enough to be used: StorageError (one line naming
    the file and the fault) if it is missing, unreadable, of another schema version, or its
    kind, sizes or shard list are not what enroll writes (a shard named by a path is refused:
    a manifest never points outside its folder)."""
    d = Path(d)
    try:
        m = json.loads((d / MANIFEST).read_text())
    except FileNotFoundError as e:
        raise StorageError(
            f"{d} has no {MANIFEST}: not a shard folder, or the run did not finish"
        ) from e
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StorageError(f"cannot read {d / MANIFEST}: {e}") from e
    bad = _manifest_problem(m)
    if bad is not None:
        raise StorageError(f"{d / MANIFEST}: {bad}")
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
        self.manifest = read_manifest(self.folder)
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
            f = h5py.File(self.folder / self.files[k], "r")
            v = f[self.GROUP].attrs.get("schema_version") if self.GROUP in f else None
            if v != SCHEMA_VERSION:
                f.close()
                raise StorageError(
                    f"{self.folder / self.files[k]}: schema version {v}, this reader knows "
                    f"{SCHEMA_VERSION}"
                )
            self._handles[k] = f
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


# manifest field -> the shards' attribute that must equal it, per kind (decoded from JSON)
_POSE_SAME = {
    ("seed",): "seed",
    ("plan_digest",): "plan_digest",
    ("kind",): "kind",
    ("classes",): "class_names",
    ("crop_size",): "crop_size",
    ("symmetry",): "symmetry",
    ("encoding", "red_beta"): "red_beta",
    ("encoding", "red_color"): "red_color",
    ("pose_config", "blend"): "blend",
    ("pose_config", "jitter_px"): "jitter_px",
    ("pose_config", "max_occlusion"): "max_occlusion",
}
_SEG_SAME = {
    ("seed",): "seed",
    ("plan_digest",): "plan_digest",
    ("kind",): "kind",
    ("classes",): "class_names",
    ("symmetry",): "symmetry",
    ("max_objects",): "max_objects",
    ("scene_config", "blend"): "blend",
}
_MISSING = object()


def _plain(v: Any) -> Any:
    """An HDF5 attribute or a manifest value as JSON would give it (for comparing the two)."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            v = json.loads(v)
        except json.JSONDecodeError:
            pass
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, np.ndarray):
        v = v.tolist()
    return json.loads(json.dumps(v, sort_keys=True))


def _field(m: dict, keys: tuple[str, ...]) -> Any:
    v: Any = m
    for k in keys:
        if not isinstance(v, dict) or k not in v:
            return _MISSING
        v = v[k]
    return v


def _filters(ds: h5py.Dataset) -> dict[int, tuple[int, ...]]:
    """Filter id -> its parameters, of a dataset's pipeline."""
    plist = ds.id.get_create_plist()
    out = {}
    for i in range(plist.get_nfilters()):
        code, _flags, values, _name = plist.get_filter(i)
        out[int(code)] = tuple(int(v) for v in values)
    return out


def _is_compressed_as(have: dict[int, tuple[int, ...]], name: str) -> bool:
    from enroll.synth.writer import compression_args

    want = compression_args(name, colour=True)
    code = {"lzf": 32000, "gzip": 1}.get(want.get("compression"), want.get("compression"))
    if code is None:
        return not have
    if code not in have:
        return False
    if code == 32001:  # Blosc: the compressor is its 7th parameter (lz4 1, zstd 5)
        return have[code][6:7] == tuple(want["compression_opts"])[6:7]
    return True


def _compression_problem(ds: h5py.Dataset, name: str) -> str | None:
    """Whether the images of a shard are compressed as the manifest's `compression` says."""
    from enroll.synth.writer import COMPRESSIONS

    if name not in COMPRESSIONS:
        return f"compression is {json.dumps(name)} in the manifest, not one enroll writes"
    have = _filters(ds)
    if _is_compressed_as(have, name):
        return None
    actual = next((c for c in COMPRESSIONS if _is_compressed_as(have, c)), "another filter")
    return f"compression is {json.dumps(name)} in the manifest, {json.dumps(actual)} in the shard"


def _attr_problems(m: dict, g: h5py.Group, entry: dict) -> list[str]:
    """The manifest's own fields against one shard's attributes (and its images' filters)."""
    out = []
    attrs = g.attrs
    same = _SEG_SAME if m.get("kind") == "seg" else _POSE_SAME
    for keys, attr in same.items():
        want = _field(m, keys)
        if want is _MISSING:
            continue  # an older manifest without the field: nothing to hold the shard to
        have = _plain(attrs[attr]) if attr in attrs else _MISSING
        if have is _MISSING or have != _plain(want):
            shown = "none" if have is _MISSING else json.dumps(have)
            out.append(
                f"{'.'.join(keys)} is {json.dumps(_plain(want))} in the manifest, {shown} in the shard"
            )
    if _plain(attrs.get("split")) != entry["split"]:
        out.append(
            f"the manifest lists it as {entry['split']}, the shard says {_plain(attrs.get('split'))}"
        )
    stem = Path(entry["file"]).stem
    number = stem.rsplit("-", 1)[-1]
    if number.isdigit() and _plain(attrs.get("shard")) != int(number):
        out.append(f"the shard calls itself number {_plain(attrs.get('shard'))}")
    if "rgb" in g:
        bad = _compression_problem(g["rgb"], m.get("compression", "none"))
        if bad:
            out.append(bad)
    return out


def verify(folder: Path | str) -> VerifyReport:
    """Check every shard the manifest lists: present, size, sha256, schema (fields, shapes,
    dtypes, row counts), and the manifest's own fields (seed, classes, crop, encoding, plan
    digest, compression, ...) against each shard's attributes. Problems are collected, one
    line each naming the shard; a manifest that cannot be read is a StorageError (one line)."""
    from enroll.synth.writer import pose_fields, seg_fields

    d = Path(folder)
    m = read_manifest(d)
    rep = VerifyReport(d)
    if m["kind"] == "seg":
        group = "seg"
        want = seg_fields(*m["image_size"], int(m["max_objects"]))
    else:
        group = "pose"
        want = pose_fields(int(m["crop_size"]))
    per_split = {"train": 0, "val": 0}
    for s in m["shards"]:
        p = d / s["file"]
        rep.checked += 1
        if not p.is_file():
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
                rep.problems += [f"{s['file']}: {x}" for x in _attr_problems(m, g, s)]
        except (OSError, KeyError, ValueError) as e:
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
