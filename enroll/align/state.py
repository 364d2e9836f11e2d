"""The alignment of an object's sequences, its undo history, and alignment.json.

State: the reference sequence (fixed), each other sequence's T_ref_s (its plate frame in the
reference's), the object frame T_ref_obj (in the reference plate frame), the symmetry spec
(object frame: it moves with the frame, `set_object_frame`) and each sequence's last
registration figures. alignment.json stores
T_obj_plate[s] = inv(T_ref_obj) · T_ref_s, so `enroll clouds` and synthesis need nothing else.

This module is the one reader and writer of alignment.json (`enroll.clouds` reads through
`parse_alignment`). Format (datasets/README.md):

    {"reference": "seq_000",
     "sequences": {"seq_000": {"T_obj_plate": 4x4, "fitness": f, "rmse_m": r, "margin": m}, ...},
     "symmetry": {"continuous": [{"axis": [0, 0, 1]}], "discrete": [4x4, ...]},
     "saved": "ISO time", "format_version": 1}

Only "sequences" with "T_obj_plate" is required (files written before this step had no more).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from enroll.dataset import FORMAT_VERSION, now_iso, read_json, write_json
from enroll.errors import EnrollError, InvalidInputError, StorageError
from enroll.geometry import inv_T, is_rigid
from enroll.symmetry import SymmetrySpec

log = logging.getLogger(__name__)

ALIGNMENT_FILE = "alignment.json"
AUTOSAVE_FILE = "alignment.autosave.json"
UNDO_DEPTH = 200


@dataclass(frozen=True)
class SequenceFit:
    """The last registration of a sequence: ICP overlap, inlier RMSE, margin to the runner-up
    (None until registered)."""

    fitness: float | None = None
    rmse_m: float | None = None
    margin: float | None = None


@dataclass(frozen=True)
class AlignmentRecord:
    """alignment.json in memory. T_obj_plate: sequence name -> (4, 4)."""

    T_obj_plate: dict[str, np.ndarray]
    reference: str | None = None
    fits: dict[str, SequenceFit] = field(default_factory=dict)
    symmetry: SymmetrySpec = field(default_factory=SymmetrySpec)
    saved: str = ""

    def to_json(self) -> dict[str, Any]:
        seqs = {}
        for name, T in self.T_obj_plate.items():
            f = self.fits.get(name, SequenceFit())
            seqs[name] = {
                "T_obj_plate": np.asarray(T).tolist(),
                "fitness": f.fitness,
                "rmse_m": f.rmse_m,
                "margin": f.margin,
            }
        return {
            "reference": self.reference or (next(iter(self.T_obj_plate), None)),
            "sequences": seqs,
            "symmetry": self.symmetry.to_json(),
            "saved": self.saved or now_iso(),
            "format_version": FORMAT_VERSION,
        }


def parse_alignment(d: Any, source: str = ALIGNMENT_FILE) -> AlignmentRecord:
    """Validate alignment.json's content; StorageError names the field that is wrong."""
    if not isinstance(d, dict):
        raise StorageError(f"{source}: expected a JSON object")
    seqs = d.get("sequences")
    if not isinstance(seqs, dict):
        raise StorageError(f"{source} has no 'sequences' object")
    Ts: dict[str, np.ndarray] = {}
    fits: dict[str, SequenceFit] = {}
    for name, entry in seqs.items():
        try:
            T = np.asarray(entry["T_obj_plate"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise StorageError(f"{source}: {name} has no valid T_obj_plate") from e
        if not is_rigid(T, atol=1e-5):
            raise StorageError(f"{source}: {name}'s T_obj_plate is not a rigid 4x4")
        Ts[str(name)] = T
        vals = {}
        for key in ("fitness", "rmse_m", "margin"):
            v = entry.get(key)
            if v is not None and not isinstance(v, (int, float)):
                raise StorageError(f"{source}: sequences.{name}.{key} is not a number")
            vals[key] = None if v is None else float(v)
        fits[str(name)] = SequenceFit(**vals)
    ref = d.get("reference")
    if ref is not None and ref not in Ts:
        raise StorageError(f"{source}: reference {ref!r} is not one of its sequences")
    version = d.get("format_version", FORMAT_VERSION)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise StorageError(f"{source}: format_version {version!r} is newer than this enroll reads")
    try:
        sym = SymmetrySpec.from_json(d.get("symmetry"))
    except InvalidInputError as e:
        raise StorageError(f"{source}: {e}") from e
    return AlignmentRecord(Ts, ref, fits, sym, str(d.get("saved", "")))


def read_alignment_file(path: Path) -> AlignmentRecord:
    return parse_alignment(read_json(path), str(path))


def write_alignment_file(path: Path, record: AlignmentRecord) -> Path:
    """Whole or not at all (`write_json`: a temporary file of its own, then a rename)."""
    write_json(path, record.to_json())
    return path


# ---------------------------------------------------------------- the live state


@dataclass(frozen=True)
class Snapshot:
    """One undoable state: T_ref_s per sequence, T_ref_obj, the symmetry, the fits."""

    T_ref: dict[str, np.ndarray]
    T_ref_obj: np.ndarray
    symmetry: SymmetrySpec
    fits: dict[str, SequenceFit]


class AlignmentState:
    """What the app (and --auto) edits, thread-safe: every browser tab and the worker threads
    share one instance. Every change pushes the previous snapshot for `undo` and autosaves."""

    def __init__(self, names: list[str], reference: str, obj_path: Path | None = None) -> None:
        if reference not in names:
            raise EnrollError(f"reference {reference} is not among the sequences {names}")
        self.names = list(names)
        self.reference = reference
        self.obj_path = obj_path
        self._lock = threading.RLock()
        self._now = Snapshot(
            {n: np.eye(4) for n in names},
            np.eye(4),
            SymmetrySpec(),
            {n: SequenceFit() for n in names},
        )
        self._undo: list[Snapshot] = []
        self.autosave_enabled = obj_path is not None

    # ---------------------------------------------------------- reading

    @property
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._now

    def T_ref(self, name: str) -> np.ndarray:
        return self.snapshot.T_ref[name].copy()

    def T_obj_plate(self, s: Snapshot | None = None) -> dict[str, np.ndarray]:
        """Each sequence's plate frame in the object frame, of snapshot `s` (default: now)."""
        s = self.snapshot if s is None else s
        T_obj_ref = inv_T(s.T_ref_obj)
        return {n: T_obj_ref @ s.T_ref[n] for n in self.names}

    def record(self, saved: str = "") -> AlignmentRecord:
        """The state as alignment.json holds it, all of one snapshot."""
        s = self.snapshot
        return AlignmentRecord(self.T_obj_plate(s), self.reference, dict(s.fits), s.symmetry, saved)

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    # ---------------------------------------------------------- changing

    def _change(self, new: Snapshot, amend: bool = False) -> None:
        # the autosave under the lock too: else a slower thread's older state lands last
        with self._lock:
            if not (amend and self._undo):
                self._undo.append(self._now)
                del self._undo[:-UNDO_DEPTH]
            self._now = new
            self.autosave()

    def set_pose(self, name: str, T_ref_s: np.ndarray, fit: SequenceFit | None = None) -> None:
        """Move sequence `name` (the reference stays fixed)."""
        if name == self.reference:
            raise InvalidInputError(f"{name} is the reference and stays fixed")
        T = np.asarray(T_ref_s, np.float64)
        if not is_rigid(T, atol=1e-5):
            raise InvalidInputError(f"pose of {name} is not a rigid transform")
        with self._lock:
            s = self._now
            poses = {**s.T_ref, name: T.copy()}
            fits = {**s.fits, name: fit if fit is not None else s.fits[name]}
            self._change(replace(s, T_ref=poses, fits=fits))

    def set_poses(
        self, poses: dict[str, np.ndarray], fits: dict[str, SequenceFit], amend: bool = False
    ) -> None:
        """Move several sequences as one undoable step (Auto-align). amend: change the last
        step instead of adding one (a correction that belongs to it)."""
        with self._lock:
            s = self._now
            new_p = dict(s.T_ref)
            new_f = dict(s.fits)
            for n, T in poses.items():
                if n != self.reference:
                    new_p[n] = np.asarray(T, np.float64).copy()
            new_f.update(fits)
            self._change(replace(s, T_ref=new_p, fits=new_f), amend=amend)

    def set_object_frame(self, T_ref_obj: np.ndarray) -> np.ndarray:
        """Move the object frame to T_ref_obj (4, 4), the symmetry with it: the symmetry is the
        object's, so it is expressed in the new frame (`SymmetrySpec.moved`), and its axes,
        which pass through the frame's origin, keep it on them (the origin asked for is moved
        onto them, `on_axes`). Returns the frame set. One undoable step: Undo restores both."""
        T = np.asarray(T_ref_obj, np.float64)
        if not is_rigid(T, atol=1e-5):
            raise InvalidInputError("the object frame is not a rigid transform")
        with self._lock:
            s = self._now
            T_new = on_axes(s.symmetry, s.T_ref_obj, T)
            spec = s.symmetry.moved(inv_T(T_new) @ s.T_ref_obj)
            self._change(replace(s, T_ref_obj=T_new, symmetry=spec))
            return T_new.copy()

    def set_frame_and_symmetry(
        self,
        T_ref_obj: np.ndarray,
        spec: SymmetrySpec,
        fits: dict[str, SequenceFit] | None = None,
        amend: bool = False,
    ) -> None:
        """A new object frame (4, 4) with a symmetry already expressed in it (a detection's),
        and optionally the fits that go with that symmetry (margins modulo it), as one step."""
        T = np.asarray(T_ref_obj, np.float64)
        if not is_rigid(T, atol=1e-5):
            raise InvalidInputError("the object frame is not a rigid transform")
        with self._lock:
            s = self._now
            new_f = {**s.fits, **(fits or {})}
            self._change(replace(s, T_ref_obj=T.copy(), symmetry=spec, fits=new_f), amend=amend)

    def set_symmetry(self, spec: SymmetrySpec, fits: dict[str, SequenceFit] | None = None) -> None:
        """The symmetry (in the object frame) and optionally the fits whose margins are taken
        modulo it, as one step."""
        with self._lock:
            s = self._now
            self._change(replace(s, symmetry=spec, fits={**s.fits, **(fits or {})}))

    def undo(self) -> bool:
        """Back one step; False when there is nothing to undo."""
        with self._lock:
            if not self._undo:
                return False
            self._now = self._undo.pop()
            self.autosave()
        return True

    def load(self, rec: AlignmentRecord) -> None:
        """Take the poses, frame and symmetry of a record (sequences it lacks stay put)."""
        ref_T = rec.T_obj_plate.get(self.reference)
        if ref_T is None:
            log.warning("the saved alignment lacks the reference %s; not restored", self.reference)
            return
        T_ref_obj = inv_T(ref_T)
        poses = {n: T_ref_obj @ T for n, T in rec.T_obj_plate.items() if n in self.names}
        poses[self.reference] = np.eye(4)
        fits = {n: f for n, f in rec.fits.items() if n in self.names}
        with self._lock:
            s = self._now
            self._now = Snapshot({**s.T_ref, **poses}, T_ref_obj, rec.symmetry, {**s.fits, **fits})
            self._undo.clear()

    # ---------------------------------------------------------- files

    def autosave(self) -> None:
        """After each change: <object>/alignment.autosave.json (alignment.json is written on
        Save only, so a file the person has not saved yet, or a malformed one, stays as it is).
        Called holding the lock, so the file on disk is always the newest state."""
        if not self.autosave_enabled or self.obj_path is None:
            return
        with self._lock:
            try:
                write_alignment_file(self.obj_path / AUTOSAVE_FILE, self.record(now_iso()))
            except StorageError as e:
                log.warning("autosave failed: %s", e)

    def save(self) -> Path:
        """alignment.json, whole or not at all; the autosave is then redundant and removed."""
        self.save_record()
        return self.obj_path / ALIGNMENT_FILE  # type: ignore[operator]

    def save_record(self) -> AlignmentRecord:
        """`save`, returning the record written (the state at that moment, for model.ply)."""
        if self.obj_path is None:
            raise EnrollError("this alignment has no object folder to save to")
        with self._lock:  # no change between the file and the autosave's removal
            record = self.record(now_iso())
            write_alignment_file(self.obj_path / ALIGNMENT_FILE, record)
            (self.obj_path / AUTOSAVE_FILE).unlink(missing_ok=True)
        return record


def on_axes(spec: SymmetrySpec, T_ref_old: np.ndarray, T_ref_new: np.ndarray) -> np.ndarray:
    """(4, 4) T_ref_new with its origin moved onto the symmetry axes of `spec` (given in the
    frame T_ref_old): the origin's step, as the old frame sees it, keeps only its part along
    `spec.fixed_directions()` (all of it without symmetry, the part along a single axis, none
    when axes meet). The rotation is T_ref_new's."""
    B = spec.fixed_directions()
    R_old, o_old = T_ref_old[:3, :3], T_ref_old[:3, 3]
    step = R_old.T @ (T_ref_new[:3, 3] - o_old)
    out = np.array(T_ref_new, np.float64, copy=True)
    out[:3, 3] = o_old + R_old @ (B @ (B.T @ step))
    return out


def restore(state: AlignmentState) -> str | None:
    """Load the newest of alignment.autosave.json and alignment.json into `state`.

    Returns a message for the person: what was restored, or which file is malformed and left
    as it is (StorageError text). None when there was nothing to restore.
    """
    if state.obj_path is None:
        return None
    main, auto = state.obj_path / ALIGNMENT_FILE, state.obj_path / AUTOSAVE_FILE
    candidates = [p for p in (auto, main) if p.exists()]
    candidates.sort(key=lambda p: -p.stat().st_mtime)
    problems = []
    for p in candidates:
        try:
            rec = read_alignment_file(p)
        except StorageError as e:
            problems.append(str(e))
            continue
        state.load(rec)
        msg = f"restored {p.name}"
        return msg + (f" ({'; '.join(problems)}: left as it is until you save)" if problems else "")
    if problems:
        return "; ".join(problems) + ": left as it is until you save"
    return None
