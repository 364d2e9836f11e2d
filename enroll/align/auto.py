"""The automatic path (`enroll align --auto`) and the steps the app's buttons share with it:
register every sequence onto the reference, merge, propose the symmetry and the object frame,
save alignment.json and model.ply."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from enroll.align.evidence import EvidenceConfig, ViewStack, refuted
from enroll.align.registration import (
    Prepared,
    Registration,
    RegistrationConfig,
    prepare,
    refine,
    register,
)
from enroll.align.save import hold, save_alignment
from enroll.align.state import AlignmentState, SequenceFit
from enroll.align.symmetry import Detection, Refuted, detect, principal_frame
from enroll.align.views import SequenceData, load_object
from enroll.dataset import ObjectDir
from enroll.geometry import inv_T, make_T, quat_from_R, rot_axis, rotation_angle, transform_points
from enroll.symmetry import SymmetrySpec

log = logging.getLogger(__name__)

# A sequence whose best alignment beats the runner-up (modulo the symmetry) by less than this
# is reported as ambiguous, for the person to check: the views and the print hardly decide.
# Measured with benchmarks/bench_align.py (3 sequences x 20 views): the 7 demo objects' margins
# were 0.108 or more; on 21 meshes not designed here, 7 of the 11 wrong answers fell under it
# (near-symmetric shapes, a print-only sphere), and so did 9 right ones, each a near-symmetric
# shape whose runner-up is its near-twin. Confident wrong answers remain (a 4.5° drift at 0.53).
AMBIGUOUS_MARGIN = 0.03


# Two sequences registered onto the reference, registered onto each other as well, should
# land where their poses put them. Measured with benchmarks/bench_align.py (its loop column):
# on the 7 demo objects and 11 meshes whose answers met the bar the loop closed within 0.1-1.5°
# modulo the symmetry found, save a jenga block (2.7°; one sequence 1.7° off) and a wheel
# whose round symmetry was found as z:6 (3.0°). Of 7 runs with an answer off the bar it opened
# by 2.5-9.2° on 5 (1.4° and 2.1° on the others), among them a thin leg 2.9° and 3.4° off
# whose margins (0.17, 0.11) had called it sure; the error shared out (`loop_closure`), it came
# to 0.2° and 0.5°.
LOOP_WARN_DEG = 2.5
# A loop open by more than this (turn, or shift of the object's origin) holds a wrong answer
# (a flip, a twin, a slide), not the small errors the three registrations share out: it is
# reported and the poses are left as they are. As far as hypotheses must lie apart to count
# as distinct answers (RegistrationConfig.distinct_deg, distinct_m).
LOOP_SHARE_MAX_DEG = 10.0
LOOP_SHARE_MAX_M = 0.01


@dataclass(frozen=True)
class Loop:
    """Sequences a and b (neither the reference), a registered onto b from where their poses
    put it: `deg`, the turn (modulo the symmetry) by which that misses a's pose, before any
    sharing; shared: whether the poses were moved to share the error out (`loop_closure`)."""

    a: str
    b: str
    deg: float
    shared: bool = False


@dataclass(frozen=True)
class AutoResult:
    """registrations: sequence name -> Registration (the reference has none). detection: the
    symmetry proposal (None when the spec was given). seconds: register (features, hypotheses,
    scoring and ICP of every sequence; wall and CPU of all threads), total (wall). loops: how
    well the poses agree with each other (`loop_closure`)."""

    state: AlignmentState
    registrations: dict[str, Registration]
    detection: Detection | None
    register_seconds: float
    seconds: float
    register_cpu_seconds: float = 0.0
    loops: tuple[Loop, ...] = ()


def merged_model(
    data: list[SequenceData], state: AlignmentState, voxel_m: float = 0.003
) -> o3d.geometry.PointCloud:
    """Every sequence's cloud moved into the reference plate frame, on one voxel grid."""
    merged = o3d.geometry.PointCloud()
    for d in data:
        c = d.cloud()
        c.transform(state.T_ref(d.name))
        merged += c
    return merged.voxel_down_sample(voxel_m)


def prepare_all(
    data: list[SequenceData], config: RegistrationConfig = RegistrationConfig(), workers: int = 2
) -> dict[str, Prepared]:
    """Every sequence `prepare`d for registration, in `workers` threads: name -> Prepared."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        return dict(zip([d.name for d in data], pool.map(lambda d: prepare(d, config), data)))


def auto_align(
    data: list[SequenceData],
    state: AlignmentState,
    prepared: dict[str, Prepared] | None = None,
    config: RegistrationConfig = RegistrationConfig(),
    workers: int = 2,
) -> dict[str, Registration]:
    """Register every sequence onto the reference and set the poses as one undoable step,
    their margins modulo the state's symmetry (`fits_modulo`).

    The sequences are prepared and registered in `workers` threads: most of the time goes
    to k-d tree queries and array arithmetic, which release the GIL, and each registration
    is seeded on its own, so the answers do not depend on the scheduling."""
    if prepared is None:
        prepared = prepare_all(data, config, workers)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        ref = prepared[state.reference]
        others = [d.name for d in data if d.name != state.reference]
        regs = dict(zip(others, pool.map(lambda n: register(prepared[n], ref, config), others)))
    state.set_poses({n: r.best.T_b_a for n, r in regs.items()}, fits_modulo(regs, state))
    return regs


@dataclass(frozen=True)
class Aligned:
    """What `align_all` did: registrations (sequence name -> Registration), the symmetry
    detection (None when the state's own symmetry was kept), the loops (`loop_closure`);
    register_seconds, register_cpu_seconds: the registrations' wall and CPU time."""

    registrations: dict[str, Registration]
    detection: Detection | None
    loops: tuple[Loop, ...]
    register_seconds: float = 0.0
    register_cpu_seconds: float = 0.0


def align_all(
    data: list[SequenceData],
    state: AlignmentState,
    prepared: dict[str, Prepared],
    config: RegistrationConfig = RegistrationConfig(),
    spec: SymmetrySpec | None = None,
) -> Aligned:
    """Auto-align, the app's button and `align --auto` alike, as one undoable step: register
    every sequence, then the symmetry and object frame (`spec` in the detected frame; else the
    state's symmetry in its frame when it has one, the person's; else the detected ones), then
    the margins modulo that symmetry (`fits_modulo`, the one margin both report, save and warn
    by), then the loops' error shared out."""
    t, c = time.perf_counter(), time.process_time()
    regs = auto_align(data, state, prepared, config)
    t, c = time.perf_counter() - t, time.process_time() - c
    det = None
    if spec is not None or state.snapshot.symmetry.is_none:
        det = propose_symmetry(data, state, prepared)
        state.set_frame_and_symmetry(
            det.T_points_obj, spec if spec is not None else det.spec, amend=True
        )
        state.set_poses({}, fits_modulo(regs, state), amend=True)
    loops = loop_closure(prepared, state, config, share=True)
    return Aligned(regs, det, loops, t, c)


def principal_axes_frame(data: list[SequenceData], state: AlignmentState) -> np.ndarray:
    """(4, 4) T_ref_obj at the merged cloud's centre, its axes the principal ones (largest
    spread first, each signed up where it can)."""
    m = merged_model(data, state)
    c, U = principal_frame(np.asarray(m.points), up=np.array([0.0, 0.0, 1.0]))
    return make_T(U, c)


def z_up_frame(T_ref_obj: np.ndarray) -> np.ndarray:
    """(4, 4) T_ref_obj turned so its z is the plate's up, its x the old x laid flat (the
    plate's x when the old x was vertical); the origin stays."""
    x = T_ref_obj[:3, 0] - T_ref_obj[2, 0] * np.array([0.0, 0.0, 1.0])
    x = np.array([1.0, 0.0, 0.0]) if np.linalg.norm(x) < 1e-6 else x / np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    return make_T(np.stack([x, np.cross(z, x), z], 1), T_ref_obj[:3, 3])


def propose_symmetry(
    data: list[SequenceData],
    state: AlignmentState,
    prepared: Mapping[str, Prepared] | None = None,
) -> Detection:
    """Detect the merged model's symmetries (in the reference plate frame); the detection's
    frame is the proposed object frame (z along the symmetry axis, or the principal axis
    nearest the plate's up). prepared: sequences already prepared for registration, whose
    view stacks the views' say reuses."""
    m = merged_model(data, state)
    return detect(
        np.asarray(m.points),
        np.asarray(m.normals),
        up=np.array([0.0, 0.0, 1.0]),
        colors=np.asarray(m.colors) if m.has_colors() else None,
        refuted=refuted_by_views(data, state, prepared),
    )


def refuted_by_views(
    data: list[SequenceData],
    state: AlignmentState,
    prepared: Mapping[str, Prepared] | None = None,
    config: EvidenceConfig = EvidenceConfig(),
) -> Refuted:
    """(M, 3) points in the reference plate frame -> (M,) bool: the views of all sequences
    say there is no surface there (`evidence.refuted`). The view stacks of `prepared`
    sequences are reused; the others are built."""
    prepared = prepared or {}

    def stack_of(d: SequenceData) -> ViewStack:
        p = prepared.get(d.name)
        return p.stack if p is not None else ViewStack(d.views, config)

    stacks = [(inv_T(state.T_ref(d.name)), stack_of(d)) for d in data]

    def views_refute(points_ref: np.ndarray) -> np.ndarray:
        return refuted([(transform_points(T, points_ref), s) for T, s in stacks], config)

    return views_refute


def ambiguous(fits: Mapping[str, SequenceFit]) -> list[str]:
    """The sequences whose margin to the runner-up is under AMBIGUOUS_MARGIN, in order."""
    return [n for n, f in fits.items() if f.margin is not None and f.margin < AMBIGUOUS_MARGIN]


def center_frame(data: list[SequenceData], state: AlignmentState, axes: np.ndarray) -> np.ndarray:
    """T_ref_obj with the origin at the merged cloud's centre and the given axes (3, 3)."""
    m = merged_model(data, state)
    return make_T(axes, np.asarray(m.points).mean(0))


def margin_modulo(
    r: Registration, spec: SymmetrySpec, T_ref_obj: np.ndarray, chosen: int = 0
) -> float:
    """The chosen alternative's score (the best's by default) minus that of the best other
    alternative that is not it turned by a symmetry element (object frame T_ref_obj (4, 4) in
    the reference's plate frame); 1.0 when every other is. Negative for a hypothesis worse
    than a distinct one. The same for the same symmetry in any frame (`SymmetrySpec.moved`)."""
    T_obj_ref = np.linalg.inv(T_ref_obj)
    pick = r.alternatives[chosen]
    for j, h in enumerate(r.alternatives):  # best first: the first distinct one is the best
        if j == chosen:
            continue
        # the alternative's pose of s relative to the chosen one, as a motion of the object
        D = T_obj_ref @ h.T_b_a @ np.linalg.inv(pick.T_b_a) @ T_ref_obj
        if spec.distance_deg(np.eye(3), D[:3, :3]) > 5.0 or np.linalg.norm(D[:3, 3]) > 0.01:
            return pick.score - h.score
    return 1.0


def fits_modulo(
    regs: Mapping[str, Registration],
    state: AlignmentState,
    spec: SymmetrySpec | None = None,
    T_ref_obj: np.ndarray | None = None,
    chosen: Mapping[str, int] | None = None,
) -> dict[str, SequenceFit]:
    """Each registration's fit, its margin taken modulo the state's symmetry in its object
    frame (or `spec` in the frame T_ref_obj (4, 4), about to be set): the margin that matters
    is to the best answer the symmetry does not make the same. The one margin enroll reports,
    saves and warns by (`ambiguous`), in the app as in `align --auto`. chosen: sequence name
    -> the alternative taken (Next hypothesis; default the best)."""
    snap = state.snapshot
    spec = snap.symmetry if spec is None else spec
    T = snap.T_ref_obj if T_ref_obj is None else T_ref_obj
    out = {}
    for n, r in regs.items():
        i = (chosen or {}).get(n, 0)
        h = r.alternatives[i]
        out[n] = SequenceFit(h.fitness, h.rmse_m, margin_modulo(r, spec, T, i))
    return out


def loop_closure(
    prepared: Mapping[str, Prepared],
    state: AlignmentState,
    config: RegistrationConfig = RegistrationConfig(),
    share: bool = False,
) -> tuple[Loop, ...]:
    """Each pair of consecutive sequences other than the reference, a registered onto b by
    the fine ICP from T_b_a = inv(T_ref_b) · T_ref_a: where that lands against where the
    poses put a (deg, modulo the state's symmetry in its object frame). The poses agree when
    every loop closes; a pose off by a few degrees opens them by as much (the margin cannot
    see it when the shape offers no distinct runner-up: a thin part turned about its length).
    Empty with fewer than three sequences.

    share: with three sequences (one loop) open by at most LOOP_SHARE_MAX_DEG and _M, the three
    registrations (a onto the reference, b onto it, a onto b) take a third of the error each,
    the least-squares poses when the three count alike: a and b each move a third of the way
    to where the other two registrations put them, as a change to the state's last step (the
    Auto-align it corrects). open3d's pose graph does not serve: it prunes a loop edge that
    disagrees as an outlier, and weighted by the clouds' overlap it moved a thin leg from 2.9°
    and 3.4° off to 4.0° and 5.7°; shared out by thirds it came to 0.2° and 0.5°."""
    snap = state.snapshot
    others = [n for n in state.names if n != state.reference]
    T_obj_plate = state.T_obj_plate()

    def reduced(L: np.ndarray, name: str) -> np.ndarray:
        """(4, 4) L, a motion in `name`'s plate frame, in its object frame less the symmetry
        element nearest it (a twin answer is no error)."""
        L_obj = T_obj_plate[name] @ L @ inv_T(T_obj_plate[name])
        return L_obj @ make_T(snap.symmetry.nearest(L_obj[:3, :3]).T, np.zeros(3))

    out, moved = [], {}
    for a, b in zip(others, others[1:]):
        T_b_a = inv_T(snap.T_ref[b]) @ snap.T_ref[a]
        h = refine(prepared[a], prepared[b], T_b_a, config, "loop", gate=False)
        # where the other two registrations put a (and b), against its own pose
        L_a = reduced(inv_T(snap.T_ref[a]) @ snap.T_ref[b] @ h.T_b_a, a)
        L_b = reduced(inv_T(snap.T_ref[b]) @ snap.T_ref[a] @ inv_T(h.T_b_a), b)
        deg = float(np.degrees(rotation_angle(L_a[:3, :3])))
        small = deg <= LOOP_SHARE_MAX_DEG and np.linalg.norm(L_a[:3, 3]) <= LOOP_SHARE_MAX_M
        ok = share and len(others) == 2 and bool(small)
        if ok:
            for n, L in ((a, L_a), (b, L_b)):
                step = inv_T(T_obj_plate[n]) @ _fraction(L, 1.0 / 3.0) @ T_obj_plate[n]
                moved[n] = snap.T_ref[n] @ step
        out.append(Loop(a, b, deg, ok))
    if moved:
        state.set_poses(moved, {}, amend=True)
    return tuple(out)


def _fraction(T: np.ndarray, f: float) -> np.ndarray:
    """(4, 4) the part f of a small rigid motion T: its turn (about the same axis) and its
    translation scaled by f (about the frame's origin; exact to first order in the angle)."""
    q = quat_from_R(T[:3, :3])  # w >= 0: the turn is the short way, 2 atan2(|v|, w)
    v = q[1:]
    s = float(np.linalg.norm(v))
    R = rot_axis(v, f * 2.0 * np.arctan2(s, q[0])) if s > 1e-12 else np.eye(3)
    return make_T(R, f * T[:3, 3])


def run_auto(
    obj: ObjectDir,
    symmetry: str | None = None,
    config: RegistrationConfig = RegistrationConfig(),
    save: bool = True,
) -> AutoResult:
    """Register, propose (or take) the symmetry, choose the object frame, and save
    alignment.json and model.ply. `symmetry`: the spec text (see enroll.symmetry) in the
    proposed frame, or None to use what detection finds. Holds the object folder's writer lock
    for the run (BusyError at once while an app or another run has it)."""
    spec = SymmetrySpec.parse(symmetry) if symmetry is not None else None
    if not save:
        return _run_auto(obj, spec, config, save)
    with hold(obj, "enroll align --auto"):
        return _run_auto(obj, spec, config, save)


def _run_auto(
    obj: ObjectDir, spec: SymmetrySpec | None, config: RegistrationConfig, save: bool
) -> AutoResult:
    t0 = time.perf_counter()
    data = load_object(obj)
    state = AlignmentState([d.name for d in data], data[0].name, obj.path)
    state.autosave_enabled = False  # one write at the end
    t1, c1 = time.perf_counter(), time.process_time()
    prepared = prepare_all(data, config)
    t_prep, c_prep = time.perf_counter() - t1, time.process_time() - c1
    done = align_all(data, state, prepared, config, spec)
    regs, det, loops = done.registrations, done.detection, done.loops
    t_reg, c_reg = t_prep + done.register_seconds, c_prep + done.register_cpu_seconds
    if save:
        save_alignment(obj, state)
    fits = state.snapshot.fits
    for n, r in regs.items():
        log.info(
            "%s: fitness %.2f, rmse %.2f mm, margin %.3f (%s)",
            n,
            r.best.fitness,
            r.best.rmse_m * 1e3,
            fits[n].margin,
            r.best.source,
        )
    for loop in loops:
        log.info("loop %s -> %s: %.2f deg", loop.a, loop.b, loop.deg)
    return AutoResult(
        state, regs, det if spec is None else det, t_reg, time.perf_counter() - t0, c_reg, loops
    )


__all__ = [
    "AMBIGUOUS_MARGIN",
    "LOOP_SHARE_MAX_DEG",
    "LOOP_SHARE_MAX_M",
    "LOOP_WARN_DEG",
    "Aligned",
    "AutoResult",
    "Loop",
    "align_all",
    "ambiguous",
    "auto_align",
    "center_frame",
    "fits_modulo",
    "loop_closure",
    "margin_modulo",
    "merged_model",
    "prepare_all",
    "principal_axes_frame",
    "propose_symmetry",
    "run_auto",
    "z_up_frame",
]
