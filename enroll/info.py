"""What is enrolled under a root, and what each object still lacks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from enroll.calib.rigfile import CalibrationError, read_rig
from enroll.dataset import ObjectDir, damaged_message, list_objects
from enroll.errors import StorageError
from enroll.mesh.record import CURRENT, mesh_status


@dataclass(frozen=True)
class ObjectSummary:
    name: str
    class_id: int
    sequences: tuple[int, ...]  # indices of complete sequences
    views: int  # over all complete sequences
    interrupted: tuple[int, ...]  # sequences with a leftover .partial folder
    damaged: tuple[int, ...]  # seq_NNN/ folders whose record or files are unusable
    calibrated: bool  # every complete sequence has T_cam_table
    clouds: int  # complete sequences with cloud.ply
    aligned: bool
    model_cloud: bool
    mesh: str  # enroll.mesh: "missing", "stale" (built before the alignment or captures changed), "current"
    missing: tuple[str, ...]  # next steps, in order, as commands or plain words


@dataclass(frozen=True)
class RootSummary:
    root: Path
    rig_calibrated: bool  # rig.json exists and is a valid calibration
    rig_problem: str | None  # why an existing rig.json is not usable
    objects: tuple[ObjectSummary, ...]


def summarize_object(obj: ObjectDir) -> ObjectSummary:
    try:
        rec = obj.record()
        rec_problem = None
    except StorageError as e:  # shown as a step to take, beside what else the object has
        rec, rec_problem = None, str(e)
    expected_sequences = rec.sequences if rec else 3
    scan = obj.scan()
    seqs = scan.complete
    records = [s.record() for s in seqs]
    interrupted = tuple(
        int(p.name[4:7]) for p in sorted(obj.path.glob("seq_[0-9][0-9][0-9].partial"))
    )
    calibrated = bool(records) and all(r.T_cam_table is not None for r in records)
    clouds = sum((s.path / "cloud.ply").exists() for s in seqs)
    aligned = (obj.path / "alignment.json").exists()
    model = (obj.path / "model.ply").exists()
    missing: list[str] = [] if rec_problem is None else [f"repair: {rec_problem}"]
    missing += [f"repair: {damaged_message(obj, seq, problem)}" for seq, problem in scan.damaged]
    absent = expected_sequences - len(seqs) - len(scan.damaged)
    if absent > 0:
        flag = " --resume" if seqs or interrupted or scan.damaged else ""
        missing.append(f"{absent} sequence(s): enroll capture --object {obj.name}{flag}")
    if seqs and not calibrated:
        missing.append("calibration: enroll calibrate, then capture again with --overwrite")
    elif seqs and clouds < len(seqs):
        missing.append(f"clouds: enroll clouds --object {obj.name}")
    if seqs and not aligned:
        missing.append("alignment of the sequences (alignment.json)")
    mesh = mesh_status(obj)
    if aligned and mesh != CURRENT:
        missing.append(f"the mesh ({mesh}): enroll mesh --object {obj.name}")
    return ObjectSummary(
        name=obj.name,
        class_id=rec.class_id if rec else 0,
        sequences=tuple(s.index for s in seqs),
        views=sum(len(r.views) for r in records),
        interrupted=interrupted,
        damaged=tuple(seq.index for seq, _ in scan.damaged),
        calibrated=calibrated,
        clouds=clouds,
        aligned=aligned,
        model_cloud=model,
        mesh=mesh,
        missing=tuple(missing),
    )


def summarize(root: Path) -> RootSummary:
    """Everything under `root`; an empty summary when nothing is there yet."""
    if root.exists() and not root.is_dir():
        raise StorageError(f"{root} is not a folder")
    problem = None
    try:
        calibrated = read_rig(root) is not None
    except (CalibrationError, StorageError) as e:
        calibrated, problem = False, str(e)
    return RootSummary(
        root=root,
        rig_calibrated=calibrated,
        rig_problem=problem,
        objects=tuple(summarize_object(o) for o in list_objects(root)),
    )
