"""The on-disk layout of enrolled objects: a contract for later stages and users' scripts.

    <root>/<object>/object.json
    <root>/<object>/seq_000/sequence.json, background/, color/, depth/, mask/, gt/ (simulated rig)
    <root>/rig.json (calibration)

`datasets/README.md` documents every field. A sequence is written into `seq_NNN.partial/` and
renamed to `seq_NNN/` only after its last view is on disk, so a `seq_NNN/` is always complete;
one whose sequence.json cannot be read or whose listed files are missing is damaged (an edit, a
lost file), and is an error naming the file wherever sequences are read, never silently left out.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from enroll.devices.base import Intrinsics
from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import write_bytes_atomic, write_text_atomic

FORMAT_VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
# Sensor noise defeats zlib's string matching, so for colour and depth Huffman-only coding after
# the SUB filter is ~2.3x faster than plain level 1 at 1920x1080, and 12 % smaller for colour.
# Masks are long runs: run-length coding, unfiltered, is ~4x faster again and tiny.
_PNG_NOISY = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_FILTER,
    cv2.IMWRITE_PNG_FILTER_SUB,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]
_PNG_MASK = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_FILTER,
    cv2.IMWRITE_PNG_FILTER_NONE,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_RLE,
]


def validate_object_name(name: str) -> str:
    """Return `name` if it is a safe folder name, else raise InvalidInputError."""
    if not _NAME_RE.fullmatch(name):
        raise InvalidInputError(
            f"invalid object name {name!r}: use 1-64 letters, digits, '_' or '-', "
            "starting with a letter or digit (no path separators, spaces or '..')"
        )
    return name


def matrix_rows(a: np.ndarray | list[list[float]]) -> tuple[tuple[float, ...], ...]:
    """A matrix as nested tuples of floats: how frozen records hold K and T_a_b."""
    return tuple(map(tuple, np.asarray(a, dtype=np.float64).tolist()))


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------- records


@dataclass(frozen=True)
class CameraRecord:
    """Intrinsics of the colour image (depth aligned to it) and the depth unit."""

    K: tuple[tuple[float, ...], ...]
    width: int
    height: int
    depth_scale: float

    @classmethod
    def from_intrinsics(cls, intr: Intrinsics, depth_scale: float) -> CameraRecord:
        return cls(matrix_rows(intr.K), intr.width, intr.height, float(depth_scale))

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_K(np.array(self.K), self.width, self.height)


@dataclass(frozen=True)
class ViewRecord:
    """One stop of the plate. Paths are relative to the sequence folder."""

    index: int
    angle_rad: float  # measured by the encoder
    timestamp: float
    color: str
    depth: str
    mask: str


@dataclass(frozen=True)
class SequenceRecord:
    complete: bool
    camera: CameraRecord
    T_cam_table: tuple[tuple[float, ...], ...] | None
    backend: dict[str, dict[str, str]]
    views: tuple[ViewRecord, ...]
    created: str = field(default_factory=now_iso)
    background: dict[str, str] = field(
        default_factory=lambda: {"color": "background/color.png", "depth": "background/depth.png"}
    )
    format_version: int = FORMAT_VERSION

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SequenceRecord:
        cam = CameraRecord(**{**d["camera"], "K": matrix_rows(d["camera"]["K"])})
        T = d.get("T_cam_table")
        return cls(
            complete=bool(d["complete"]),
            camera=cam,
            T_cam_table=None if T is None else matrix_rows(T),
            backend=d.get("backend", {}),
            views=tuple(ViewRecord(**v) for v in d["views"]),
            created=d.get("created", ""),
            background=d.get("background", {}),
            format_version=int(d.get("format_version", FORMAT_VERSION)),
        )

    @property
    def T_cam_table_array(self) -> np.ndarray | None:
        """(4, 4) float64, or None before calibration."""
        return None if self.T_cam_table is None else np.array(self.T_cam_table, dtype=np.float64)


@dataclass(frozen=True)
class ObjectRecord:
    """object.json. sequences: how many resting poses the capture was asked for (the most any
    run asked), so that `enroll info` knows what is missing."""

    name: str
    class_id: int
    created: str = field(default_factory=now_iso)
    notes: str = ""
    sequences: int = 3
    format_version: int = FORMAT_VERSION


# ---------------------------------------------------------------- file helpers


def ensure_writable(root: Path) -> None:
    """Create `root` if needed and check that files can be written in it, or StorageError.

    Called before any hardware moves, so a read-only or full disk is one line, not a failure
    after the person has placed the object.
    """
    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".enroll-write-test-"):
            pass
    except OSError as e:
        raise StorageError(f"cannot write to {root}: {e.strerror or e}") from e


def write_json(path: Path, data: Any) -> None:
    """Write JSON whole or not at all (`fileio.write_text_atomic`): the old file survives a crash."""
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise StorageError(f"missing file {path}") from e
    except (OSError, json.JSONDecodeError) as e:
        raise StorageError(f"cannot read {path}: {e}") from e


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an 8-bit RGB (H, W, 3), 16-bit depth (H, W) or 8-bit mask (H, W) image as PNG.

    Encodes in memory and writes with Python so that a full disk raises StorageError (cv2.imwrite
    only returns False).
    """
    # RGB -> OpenCV's BGR; cvtColor is ~10x faster than copying a reversed view at 1080p.
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else np.ascontiguousarray(image)
    params = _PNG_MASK if image.ndim == 2 and image.dtype == np.uint8 else _PNG_NOISY
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise StorageError(f"cannot encode {path.name} ({image.dtype}, {image.shape})")
    write_bytes_atomic(path, buf)  # the encoded array itself: no 3 MB copy


def read_png(path: Path) -> np.ndarray:
    """Read a PNG written by `write_png`: RGB (H, W, 3) uint8, or (H, W) uint8/uint16 as stored."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise StorageError(f"cannot read image {path}")
    if img.ndim == 3 and img.shape[2] == 3:  # cvtColor: ~30x faster than a reversed copy
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img[..., ::-1].copy() if img.ndim == 3 else img


# ---------------------------------------------------------------- folders


@dataclass(frozen=True)
class SequenceDir:
    """A sequence folder, `seq_NNN/` (or its `.partial` twin while being written)."""

    path: Path

    @property
    def index(self) -> int:
        return int(self.path.name.split(".")[0].removeprefix("seq_"))

    @property
    def is_complete(self) -> bool:
        """True for a renamed-into-place sequence whose record reads and whose files are all
        there; a `.partial` folder never is. A damaged `seq_NNN/` is not complete either, but is
        not merely unfinished: `problem()` says what is wrong with it."""
        return self.path.suffix != ".partial" and self.problem() is None

    def problem(self) -> str | None:
        """What makes this `seq_NNN/` unusable, naming the file (None when it is whole).

        A `seq_NNN/` appears only by renaming a sequence whose views were all on disk, so an
        unreadable sequence.json or a missing view file is damage (an edit, a lost file, two
        writers at once), never a capture still under way.
        """
        try:
            self.checked_record()
        except StorageError as e:
            return str(e)
        return None

    def checked_record(self) -> SequenceRecord:
        """`record()`, after checking that it says complete and that every file it lists exists;
        StorageError naming the first missing or unreadable file otherwise."""
        rec = self.record()
        if not rec.complete:
            raise StorageError(f"{self.path / 'sequence.json'} says the sequence is not complete")
        names = [*rec.background.values()]
        for v in rec.views:
            names += [v.color, v.depth, v.mask]
        for name in names:
            if not (self.path / name).is_file():
                raise StorageError(f"missing file {self.path / name} (listed in its sequence.json)")
        return rec

    def record(self) -> SequenceRecord:
        """sequence.json, or StorageError naming it when it is missing, not JSON or not a record."""
        f = self.path / "sequence.json"
        d = read_json(f)
        try:
            return SequenceRecord.from_json(d)
        except KeyError as e:
            raise StorageError(f"{f} is not a valid sequence record: no {e.args[0]!r}") from e
        except (TypeError, ValueError, AttributeError) as e:
            raise StorageError(f"{f} is not a valid sequence record: {e}") from e

    def write_record(self, rec: SequenceRecord) -> None:
        write_json(self.path / "sequence.json", rec.to_json())

    def load_color(self, view: ViewRecord) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_png(self.path / view.color)

    def load_depth(self, view: ViewRecord) -> np.ndarray:
        """(H, W) uint16 in units of camera.depth_scale, 0 = no depth."""
        return read_png(self.path / view.depth)

    def load_mask(self, view: ViewRecord) -> np.ndarray:
        """(H, W) bool, True = object."""
        return read_png(self.path / view.mask) > 127

    def load_background(self) -> tuple[np.ndarray, np.ndarray]:
        """(color (H, W, 3) uint8, depth (H, W) uint16) of the empty plate."""
        return read_png(self.path / "background/color.png"), read_png(
            self.path / "background/depth.png"
        )

    def load_ground_truth(self) -> dict[str, Any] | None:
        """gt/poses.json of a simulated capture, or None for a real one."""
        f = self.path / "gt" / "poses.json"
        return read_json(f) if f.exists() else None

    def load_gt_mask(self, index: int) -> np.ndarray:
        """(H, W) bool ground-truth object mask of view `index` (simulated rig only)."""
        return read_png(self.path / "gt" / "mask" / f"{index:03d}.png") > 127


@dataclass(frozen=True)
class ObjectDir:
    """`<root>/<name>/`: one enrolled object."""

    root: Path
    name: str

    def __post_init__(self) -> None:
        validate_object_name(self.name)

    @property
    def path(self) -> Path:
        return self.root / self.name

    def sequence(self, index: int) -> SequenceDir:
        return SequenceDir(self.path / f"seq_{index:03d}")

    def partial(self, index: int) -> SequenceDir:
        return SequenceDir(self.path / f"seq_{index:03d}.partial")

    def sequences(self) -> list[SequenceDir]:
        """Complete sequences, in index order; StorageError naming the file if a `seq_NNN/` is
        damaged (see `SequenceDir.problem`): a sequence is never silently left out."""
        scan = self.scan()
        if scan.damaged:
            seq, problem = scan.damaged[0]
            raise StorageError(damaged_message(self, seq, problem))
        return scan.complete

    def scan(self) -> SequenceScan:
        """Every `seq_NNN/` folder, sorted into complete and damaged ones (index order)."""
        complete: list[SequenceDir] = []
        damaged: list[tuple[SequenceDir, str]] = []
        if self.path.is_dir():
            for p in sorted(self.path.glob("seq_[0-9][0-9][0-9]")):
                seq = SequenceDir(p)
                problem = seq.problem()
                if problem is None:
                    complete.append(seq)
                else:
                    damaged.append((seq, problem))
        return SequenceScan(complete, damaged)

    def record(self) -> ObjectRecord | None:
        f = self.path / "object.json"
        if not f.exists():
            return None
        d = read_json(f)
        try:
            rec = ObjectRecord(**d)
        except TypeError as e:  # a field missing or unknown, or not an object at all
            raise StorageError(f"{f} is not a valid object record: {e}") from e
        for name, kind in (("name", str), ("class_id", int), ("sequences", int)):
            value = getattr(rec, name)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise StorageError(
                    f"{f} is not a valid object record: {name} must be "
                    f"{'an integer' if kind is int else 'a string'}, not {value!r}"
                )
        return rec

    def write_record(self, rec: ObjectRecord) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StorageError(f"cannot create {self.path}: {e.strerror or e}") from e
        write_json(self.path / "object.json", asdict(rec))

    def commit_partial(self, index: int) -> SequenceDir:
        """Rename `seq_NNN.partial/` into place as `seq_NNN/` (replacing an old one)."""
        src, dst = self.partial(index).path, self.sequence(index).path
        try:
            if dst.exists():
                shutil.rmtree(dst)
            os.replace(src, dst)
        except OSError as e:
            raise StorageError(f"cannot move {src} into place: {e.strerror or e}") from e
        return SequenceDir(dst)


@dataclass(frozen=True)
class SequenceScan:
    """An object's `seq_NNN/` folders: those whole, and those damaged with what is wrong."""

    complete: list[SequenceDir]
    damaged: list[tuple[SequenceDir, str]]


def damaged_message(obj: ObjectDir, seq: SequenceDir, problem: str) -> str:
    """One line for a damaged sequence: what is wrong, and how a user proceeds."""
    return (
        f"{seq.path.name} of {obj.name} is damaged: {problem}; restore the file or move "
        f"{seq.path} away, or capture it again: enroll capture --object {obj.name} --resume "
        "in a terminal (it asks first), or --overwrite (every sequence)"
    )


def list_objects(root: Path) -> list[ObjectDir]:
    """Every object folder under `root` (those with an object.json), sorted by name."""
    if not root.is_dir():
        return []
    out = []
    for p in sorted(root.iterdir()):
        if (p / "object.json").exists() and _NAME_RE.fullmatch(p.name):
            out.append(ObjectDir(root, p.name))
    return out
