"""Registration, the alignment state and alignment.json, on a small simulated capture."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from test_align_capture import epsom  # noqa: F401  (the session's capture)

from enroll.align.auto import run_auto
from enroll.align.evidence import EvidenceConfig, ViewStack, evidence
from enroll.align.registration import (
    RegistrationConfig,
    prepare,
    refine,
    register,
    score,
    score_many,
)
from enroll.align.state import AUTOSAVE_FILE, AlignmentState, read_alignment_file, restore
from enroll.align.truth import relative_error, true_T_obj_plate
from enroll.align.views import load_object
from enroll.clouds import read_alignment
from enroll.dataset import ObjectDir, write_json
from enroll.devices.mock import demo_mesh
from enroll.errors import EnrollError, StorageError
from enroll.geometry import inv_T, make_T, rot_axis, rotation_angle
from enroll.symmetry import SymmetrySpec

BAR_DEG, BAR_MM = 2.0, 3.0


def _errors(obj: ObjectDir, T_obj_plate: dict[str, np.ndarray], ref: str, sym: SymmetrySpec):
    truth = {s.path.name: true_T_obj_plate(s) for s in obj.sequences()}
    c = demo_mesh(obj.name).vertices.mean(0)
    out = {}
    for n, T in T_obj_plate.items():
        if n != ref:
            out[n] = relative_error(inv_T(T_obj_plate[ref]) @ T, truth[ref], truth[n], sym, c)
    return out


def test_evidence_rejects_a_flip_the_overlap_prefers(epsom: ObjectDir) -> None:  # noqa: F811
    data = load_object(epsom)
    seqs = epsom.sequences()
    T_true = inv_T(true_T_obj_plate(seqs[0])) @ true_T_obj_plate(seqs[1])
    stack = ViewStack(data[0].views, EvidenceConfig())
    p = data[1].points[::5]
    good = evidence(p @ T_true[:3, :3].T + T_true[:3, 3], stack)
    c = data[0].points.mean(0)
    F = rot_axis([1.0, 0.0, 0.0], np.pi)
    T_flip = make_T(F, c - F @ c) @ T_true
    bad = evidence(p @ T_flip[:3, :3].T + T_flip[:3, 3], stack)
    assert good.violate < 0.05
    assert bad.violate > 0.2
    # mirrored under the plate: hidden from every camera by the plate, so only the plate
    # itself says these points cannot be there
    q = p @ T_true[:3, :3].T + T_true[:3, 3]
    under = evidence(q * [1.0, 1.0, -1.0] - [0.0, 0.0, 0.01], stack)
    assert under.violate > 0.9


def test_register_recovers_the_true_relative_pose(epsom: ObjectDir) -> None:  # noqa: F811
    data = load_object(epsom)
    P = [prepare(d) for d in data]
    seqs = epsom.sequences()
    truth = [true_T_obj_plate(s) for s in seqs]
    c = demo_mesh("utility_brush").vertices.mean(0)
    for k in (1, 2):
        r = register(P[k], P[0])
        e = relative_error(r.best.T_b_a, truth[0], truth[k], SymmetrySpec(), c)
        assert e.rot_deg < BAR_DEG and e.trans_mm < BAR_MM, (k, e, r.best.source)
        assert r.margin > 0
        # refining from where the answer is stays there
        h = refine(P[k], P[0], r.best.T_b_a)
        e2 = relative_error(h.T_b_a, truth[0], truth[k], SymmetrySpec(), c)
        assert e2.rot_deg < BAR_DEG and e2.trans_mm < BAR_MM


def test_hypotheses_scored_together_score_as_each_alone(epsom: ObjectDir) -> None:  # noqa: F811
    """score_many projects many hypotheses in one pass (in chunks): each must get the scores
    it gets alone, across a chunk's end, with no hypothesis's points counted for another."""
    data = load_object(epsom)
    a, b = prepare(data[1]), prepare(data[0])
    seqs = epsom.sequences()
    T_true = inv_T(true_T_obj_plate(seqs[0])) @ true_T_obj_plate(seqs[1])
    c = data[0].points.mean(0)
    Ts = [make_T(np.eye(3), [0.002 * k, -0.001 * k, 0.0]) @ T_true for k in range(-9, 10)]
    for deg in (90.0, 180.0):
        F = rot_axis([1.0, 0.0, 0.0], np.radians(deg))
        Ts.append(make_T(F, c - F @ c) @ T_true)
    cfg = RegistrationConfig()
    together = score_many(np.stack(Ts), a, b, cfg, [f"h{k}" for k in range(len(Ts))])
    alone = [score(T, a, b, cfg, f"h{k}") for k, T in enumerate(Ts)]
    assert len(together) == len(Ts) > 16  # more than one chunk
    for t, s in zip(together, alone):
        assert (t.source, t.violate, t.agree, t.colour) == (s.source, s.violate, s.agree, s.colour)
        np.testing.assert_array_equal(t.T_b_a, s.T_b_a)
    # and the hypotheses differ, so a mix-up would show
    assert alone[9].violate < 0.05 < alone[-1].violate
    assert len({h.agree for h in alone}) > 10


def test_auto_says_which_sequences_are_ambiguous(
    epsom: ObjectDir,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`enroll align --auto` names each sequence whose margin to the runner-up is under
    AMBIGUOUS_MARGIN and says how to check it; the brush's margins are well over it."""
    import enroll.align.auto as auto
    from enroll.align.state import SequenceFit
    from enroll.cli import main

    fits = {"a": SequenceFit(0.9, 0.001, 0.5), "b": SequenceFit(0.9, 0.001, 0.01)}
    assert auto.ambiguous({**fits, "ref": SequenceFit()}) == ["b"]
    argv = ["align", "--object", epsom.path.name, "--root", str(epsom.path.parent), "--auto"]
    assert main(argv) == 0
    assert "step through" not in capsys.readouterr().out
    monkeypatch.setattr(auto, "AMBIGUOUS_MARGIN", 100.0)  # every margin under it
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "seq_001: the runner-up" in out and "seq_002: the runner-up" in out
    assert f"enroll align --object {epsom.path.name}" in out


def test_the_loop_closes_on_right_poses_and_opens_by_a_turn_of_one(
    epsom: ObjectDir,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Registered onto each other, two sequences land where their poses put them when those
    are right; one pose turned by 5° opens the loop by about as much, and the CLI says so.
    Shared out, the three registrations take a third each: the turned pose comes back two
    thirds of the way, the other moves a third, the loop is left a third open, and one Undo
    takes back the change and the sharing together."""
    import enroll.align.auto as auto
    from enroll.align.state import SequenceFit
    from enroll.cli import main
    from enroll.geometry import transform_points

    r = run_auto(epsom, save=False)
    assert [(lp.a, lp.b) for lp in r.loops] == [("seq_001", "seq_002")]
    assert r.loops[0].deg < auto.LOOP_WARN_DEG / 2 and r.loops[0].shared
    P = auto.prepare_all(load_object(epsom))
    st = r.state
    T1, T2 = st.T_ref("seq_001"), st.T_ref("seq_002")
    c = transform_points(T2, P["seq_002"].center[None])[0]

    def off_deg(name: str, T: np.ndarray) -> float:
        return float(np.degrees(rotation_angle(st.T_ref(name)[:3, :3] @ T[:3, :3].T)))

    for axis in ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]):
        R = rot_axis(axis, np.radians(5.0))
        st.set_pose("seq_002", make_T(R, c - R @ c) @ T2, SequenceFit())
        (loop,) = auto.loop_closure(P, st)
        assert 3.5 < loop.deg < 6.5 and not loop.shared, (axis, loop)
        (loop,) = auto.loop_closure(P, st, share=True)
        assert loop.shared
        assert 0.4 * loop.deg < off_deg("seq_002", T2) < 0.9 * loop.deg, axis
        assert 0.1 * loop.deg < off_deg("seq_001", T1) < 0.6 * loop.deg, axis
        (after,) = auto.loop_closure(P, st)
        assert after.deg < 0.6 * loop.deg, (axis, after)
        assert st.undo()  # the turn and its sharing, at once
        np.testing.assert_allclose(st.T_ref("seq_002"), T2)
        np.testing.assert_allclose(st.T_ref("seq_001"), T1)
    argv = ["align", "--object", epsom.path.name, "--root", str(epsom.path.parent), "--auto"]
    assert main(argv) == 0
    assert "disagree" not in capsys.readouterr().out
    monkeypatch.setattr(auto, "LOOP_WARN_DEG", 0.0)
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "seq_001 and seq_002 disagreed by" in out and "share that error out" in out


def test_auto_writes_alignment_and_model_meeting_the_bar(epsom: ObjectDir) -> None:  # noqa: F811
    r = run_auto(epsom)
    rec = read_alignment_file(epsom.path / "alignment.json")
    assert rec.reference == "seq_000"
    assert set(rec.T_obj_plate) == {"seq_000", "seq_001", "seq_002"}
    for n, e in _errors(epsom, rec.T_obj_plate, rec.reference, SymmetrySpec()).items():
        assert e.rot_deg < BAR_DEG and e.trans_mm < BAR_MM, (n, e)
    assert rec.symmetry.is_none  # the brush has no symmetry
    assert (epsom.path / "model.ply").exists()
    # enroll clouds reads it through the same reader
    assert set(read_alignment(epsom).T_obj_plate) == set(rec.T_obj_plate)
    assert r.seconds > 0
    d = json.loads((epsom.path / "alignment.json").read_text())
    assert d["format_version"] == 1 and "saved" in d and "symmetry" in d
    assert all("fitness" in v and "rmse_m" in v for v in d["sequences"].values())


def test_state_undo_autosave_and_restore(tmp_path) -> None:
    obj = tmp_path / "thing"
    obj.mkdir()
    st = AlignmentState(["seq_000", "seq_001"], "seq_000", obj)
    T1 = make_T(rot_axis([0, 0, 1], 0.3), [0.01, 0, 0])
    st.set_pose("seq_001", T1)
    assert (obj / AUTOSAVE_FILE).exists() and not (obj / "alignment.json").exists()
    T2 = make_T(rot_axis([1, 0, 0], 0.2), [0, 0.02, 0])
    st.set_pose("seq_001", T2)
    assert st.undo()
    np.testing.assert_allclose(st.T_ref("seq_001"), T1)
    assert st.undo() and not st.undo()
    np.testing.assert_allclose(st.T_ref("seq_001"), np.eye(4))
    with pytest.raises(EnrollError):
        st.set_pose("seq_000", T1)  # the reference is fixed
    st.set_pose("seq_001", T2)
    st.set_object_frame(make_T(np.eye(3), [0, 0, 0.05]))
    st.set_symmetry(SymmetrySpec.parse("z:continuous,x:2"))
    st.save()
    again = AlignmentState(["seq_000", "seq_001"], "seq_000", obj)
    assert restore(again) == "restored alignment.json"
    np.testing.assert_allclose(again.T_ref("seq_001"), T2, atol=1e-12)
    np.testing.assert_allclose(again.snapshot.T_ref_obj[:3, 3], [0, 0, 0.05])
    assert again.snapshot.symmetry.describe() == "z:continuous,x:2"
    T_obj = again.T_obj_plate()
    np.testing.assert_allclose(T_obj["seq_000"][:3, 3], [0, 0, -0.05])


def test_malformed_alignment_names_the_field_and_is_left_alone(tmp_path) -> None:
    obj = tmp_path / "thing"
    obj.mkdir()
    bad = {"sequences": {"seq_000": {"T_obj_plate": np.eye(4).tolist(), "fitness": "high"}}}
    write_json(obj / "alignment.json", bad)
    before = (obj / "alignment.json").read_text()
    with pytest.raises(StorageError, match="fitness"):
        read_alignment_file(obj / "alignment.json")
    st = AlignmentState(["seq_000", "seq_001"], "seq_000", obj)
    msg = restore(st)
    assert msg is not None and "fitness" in msg and "left as it is" in msg
    st.set_pose("seq_001", make_T(np.eye(3), [0.01, 0, 0]))  # autosaves elsewhere
    assert (obj / "alignment.json").read_text() == before
    # the old shape (sequences with T_obj_plate only) still reads
    write_json(
        obj / "alignment.json", {"sequences": {"seq_000": {"T_obj_plate": np.eye(4).tolist()}}}
    )
    assert read_alignment_file(obj / "alignment.json").reference is None


def test_too_few_sequences_name_the_step(tmp_path, epsom: ObjectDir) -> None:  # noqa: F811
    with pytest.raises(EnrollError, match="enroll capture"):
        load_object(ObjectDir(tmp_path, "nothing"))


def test_a_cloud_without_normals_names_the_step(tmp_path, epsom: ObjectDir) -> None:  # noqa: F811
    import shutil

    from enroll.clouds import read_cloud, write_cloud

    shutil.copytree(epsom.path, tmp_path / epsom.name)
    obj = ObjectDir(tmp_path, epsom.name)
    f = obj.sequences()[1].path / "cloud.ply"
    bare = read_cloud(f)
    bare.normals = type(bare.normals)()
    write_cloud(f, bare)
    assert not read_cloud(f).has_normals()
    with pytest.raises(EnrollError, match=f"enroll clouds --object {epsom.name}"):
        load_object(obj)


def _looking_down(height_m: float, size_px: int = 40, f_px: float = 200.0):
    """A pinhole camera height_m above the plate looking straight down: K (3, 3), T_cam_plate
    (camera x = plate x, camera y = -plate y, camera z = -plate z)."""
    K = np.array([[f_px, 0.0, size_px / 2], [0.0, f_px, size_px / 2], [0.0, 0.0, 1.0]])
    return K, make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, height_m])


def _on_column(K: np.ndarray, u: int, z_cam: float, rows: range) -> np.ndarray:
    """Plate-frame points seen at pixel column u, rows `rows`, z_cam from the camera above."""
    x = (u - K[0, 2]) * z_cam / K[0, 0]
    y = (np.asarray(rows, float) - K[1, 2]) * z_cam / K[1, 1]
    return np.stack([np.full(len(y), x), y, np.full(len(y), 0.5 - z_cam)], 1) * [1, -1, 1]


def test_evidence_does_not_contradict_a_thin_part_a_pixel_off_its_depth() -> None:
    """A bar 1 px wide, 20 mm above the plate, measured at column 20; points on it that
    project onto column 21 (a pixel off: rounding, calibration, IR-to-colour registration)
    see the plate 20 mm behind them there. That is no proof of free space; 3 px off is."""
    from enroll.align.views import ViewData

    K, T = _looking_down(0.5)
    depth = np.full((40, 40), 0.5, np.float32)  # the plate
    depth[:, 20] = 0.48  # the bar
    depth[:, 22] = 0.0  # its shadow: no depth
    mask = np.zeros((40, 40), bool)
    mask[:, 20] = True
    stack = ViewStack((ViewData(K, T, mask, depth),), EvidenceConfig())
    rows = range(10, 30)
    assert evidence(_on_column(K, 20, 0.48, rows), stack).violate == 0.0
    assert evidence(_on_column(K, 21, 0.48, rows), stack).violate == 0.0
    # a hole says nothing, though the plate was measured beside it
    assert evidence(_on_column(K, 22, 0.48, rows), stack).violate == 0.0
    # well clear of the bar: seen-through space
    assert evidence(_on_column(K, 24, 0.48, rows), stack).violate == 1.0


def test_refuted_where_most_views_saw_through_or_outside_the_mask() -> None:
    """The views refute a surface at a point where more than `violate_frac` of the views whose
    image it falls in saw through it or saw it outside the mask; a pixel without depth (a
    shiny part) or a point behind what a view measured says nothing, and one view of several
    seeing the background (a curved surface's limb, a pixel off) is outvoted."""
    from enroll.align.evidence import refuted
    from enroll.align.views import ViewData

    K, T = _looking_down(0.5)
    depth = np.full((40, 40), 0.5, np.float32)  # the plate
    depth[:, 20] = 0.48  # a bar 20 mm high
    depth[:, 22] = 0.0  # no depth
    mask = np.zeros((40, 40), bool)
    mask[:, 18:25] = True  # the bar and a shiny rim beside it
    one = ViewStack((ViewData(K, T, mask, depth),), EvidenceConfig())
    rows = range(10, 30)

    def refutes(col: int, z: float, stacks: list[ViewStack]) -> np.ndarray:
        p = _on_column(K, col, z, rows)
        return refuted([(p, s) for s in stacks])

    assert refutes(24, 0.47, [one]).all()  # in the air over the plate, seen through
    assert refutes(32, 0.495, [one]).all()  # outside the mask, though not seen through
    assert not refutes(20, 0.479, [one]).any()  # on the bar
    assert not refutes(20, 0.49, [one]).any()  # inside the bar, behind what was measured
    assert not refutes(22, 0.47, [one]).any()  # no depth there
    # a second sequence's three views saw a surface there: one view of four is outvoted
    # (violate_frac 0.3), two of five are not
    flat = np.full((40, 40), 0.47, np.float32)
    other = ViewStack((ViewData(K, T, mask, flat),) * 3, EvidenceConfig())
    assert not refutes(24, 0.47, [one, other]).any()
    assert refutes(24, 0.47, [one, one, other]).all()


def test_point_rows_hold_a_flat_object_in_its_plane() -> None:
    """Plane rows alone leave a flat cloud free to slide and turn in its own plane (every
    normal is nearly +z), so noise moves it there: started at the truth, two noisy samplings
    of one L-shaped patch drift apart. Weak point rows hold them (worst of five draws)."""
    from scipy.spatial import cKDTree

    from enroll.align.icp import robust_icp

    def sample(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        g = rng.uniform([0.0, 0.0], [0.06, 0.02], (3 * n, 2))
        g = g[(g[:, 0] < 0.03) | (g[:, 1] < 0.008)][:n]  # an L: no symmetry in the plane
        p = np.concatenate([g, 0.003 + rng.normal(0.0, 0.0005, (n, 1))], 1)
        nrm = np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, 0.1, (n, 3))
        return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)

    drift: dict[float, float] = {0.0: 0.0, 0.1: 0.0}
    for seed in range(5):
        rng = np.random.default_rng(seed)
        (src, sn), (dst, dn) = sample(rng, 800), sample(rng, 1500)
        for w in drift:
            T, _, _ = robust_icp(
                src, sn, cKDTree(dst), dst, dn, np.eye(4), 10, 0.016, 0.005, 0.5, point_weight=w
            )
            drift[w] = max(drift[w], float(np.linalg.norm(T[:3, 3])))
    assert drift[0.0] > 0.001
    assert drift[0.1] < 0.0005


def test_colour_compares_chromaticity_not_brightness() -> None:
    """The lamp stays put while the plate turns, so one grey face is brighter in the resting
    pose that turns it up: that must still match, while a hue change of the print must not."""
    from enroll.align.registration import chroma, chroma_match

    grey_up = np.array([[0.80, 0.80, 0.80]])
    grey_side = np.array([[0.35, 0.35, 0.35]])  # the same paint, turned away from the lamp
    red, orange = np.array([[0.70, 0.20, 0.20]]), np.array([[0.70, 0.45, 0.15]])
    tol = 0.05
    assert chroma_match(chroma(grey_up), chroma(grey_side), tol).all()
    assert not chroma_match(chroma(red), chroma(orange), tol).any()
    assert not chroma_match(chroma(grey_up), chroma(red), tol).any()


def test_evidence_refutes_points_outside_the_mask_low_over_the_plate() -> None:
    """A thin plate lying flat: points 3 mm over the plate, outside the mask, stand in front
    of the measured plate by less than the free-space tolerance, so depth alone cannot refute
    them (the flipped and shifted thin plate scored as well as the truth); the mask does."""
    from enroll.align.views import ViewData

    K, T = _looking_down(0.5)
    depth = np.full((40, 40), 0.5, np.float32)  # the plate everywhere
    depth[10:30, 10:20] = 0.497  # the 3 mm plate object
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:20] = True
    config = EvidenceConfig()
    stack = ViewStack((ViewData(K, T, mask, depth),), config)
    rows = range(12, 28)
    on = _on_column(K, 15, 0.497, rows)
    off = _on_column(K, 27, 0.497, rows)  # 7 px right of the object: over bare plate
    assert evidence(on, stack, config).violate == 0.0
    assert evidence(off, stack, config).violate == 1.0
    depth_only = EvidenceConfig(depth_only=True)
    stack_d = ViewStack((ViewData(K, T, mask, depth),), depth_only)
    assert evidence(off, stack_d, depth_only).violate == 0.0


def test_polish_takes_the_middle_of_the_accepted_shifts() -> None:
    """Views accept shifts -1..3 mm equally (a plateau); the middle (1 mm) is taken, not the
    first best one a climb from 0 reaches."""
    from enroll.align.registration import best_run

    v = np.array([0.2, 0.5, 0.9, 1.0, 0.998, 1.0, 0.999, 0.5, 0.9])  # steps -4..4
    assert best_run(v, 0.006) == (3, 6)
    assert best_run(v, 0.0) == (3, 3)  # no tolerance: the first maximum alone


def _blob(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points and outward normals on a lumpy closed surface 5-8 cm across resting
    on the plate (z >= 0), with no symmetry."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 0.03 + 0.006 * d[:, 0] ** 2 + 0.004 * d[:, 1] * d[:, 2] + 0.003 * d[:, 0]
    p = d * r[:, None] * [1.3, 1.0, 0.8]
    p[:, 2] -= p[:, 2].min()
    return p, d


def test_batch_icp_is_robust_icp_for_every_start() -> None:
    """The batched ICP of the hypotheses gives each start what robust_icp gives it alone
    (point rows, plate rows, trimming, stopping), for starts near and far."""
    from scipy.spatial import cKDTree

    from enroll.align.icp import batch_icp, robust_icp

    rng = np.random.default_rng(4)
    dst, dst_n = _blob(rng, 1500)
    src, src_n = _blob(np.random.default_rng(5), 600)
    tree = cKDTree(dst)
    starts = [np.eye(4), make_T(rot_axis([0, 0, 1], 0.2), [0.004, -0.003, 0.002])]
    starts += [make_T(rot_axis([1, 0, 0], np.pi), [0.0, 0.0, 0.05]), make_T(np.eye(3), [0.3, 0, 0])]
    args = (src, src_n, tree, dst, dst_n)
    Tb, fb, rb = batch_icp(*args, np.stack(starts), 10, 0.016, 0.005, 0.5, True, 0.1)
    for k, T0 in enumerate(starts):
        T, f, r = robust_icp(*args, T0, 10, 0.016, 0.005, 0.5, True, point_weight=0.1)
        np.testing.assert_allclose(Tb[k], T, atol=1e-9)
        assert fb[k] == pytest.approx(f) and (rb[k] == pytest.approx(r) or np.isinf(r))
    assert fb[3] == 0.0  # 30 cm away: nothing pairs, the pose stays where it started
    np.testing.assert_allclose(Tb[3], starts[3])


def test_icp_stops_once_converged(monkeypatch: pytest.MonkeyPatch) -> None:
    """Started 3 mm and 3° off, the ICP of two samplings of one surface takes the steps it
    needs and stops when they shrink under `CONVERGED` with its threshold settled, not after
    every iteration it is allowed (its threshold never reaches the floor: 3 rmse above it),
    and lands where running them all does, to within a tenth of a millimetre."""
    from scipy.spatial import cKDTree

    import enroll.align.icp as icp

    box = trimesh.creation.box([0.06, 0.04, 0.03])
    post = trimesh.creation.cylinder(radius=0.012, height=0.03)
    post.apply_translation([0.02, 0.01, 0.03])  # off centre: no symmetry
    mesh = trimesh.util.concatenate([box, post])

    def sample(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        p, f = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
        noise = np.random.default_rng(seed).normal(0.0, 0.0003, (len(p), 3))
        return np.asarray(p) + noise, mesh.face_normals[f]

    (dst, dst_n), (src, src_n) = sample(3000, 1), sample(1500, 2)
    start = make_T(rot_axis([1, 2, 0], np.radians(3.0)), [0.003, 0.0, 0.001])
    args = (src, src_n, cKDTree(dst), dst, dst_n, start, 60, 0.008, 0.002, 0.5)
    steps: list[np.ndarray] = []
    real = icp.small_rot
    monkeypatch.setattr(icp, "small_rot", lambda w: steps.append(w) or real(w))
    T, _, _ = icp.robust_icp(*args, symmetric=True)
    assert len(steps) < 30
    monkeypatch.setattr(icp, "CONVERGED", 0.0)
    steps.clear()
    T_all, _, _ = icp.robust_icp(*args, symmetric=True)
    assert len(steps) == 60
    D = T @ np.linalg.inv(T_all)
    assert np.linalg.norm(D[:3, 3]) < 1e-4
    assert np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) < 0.01


def test_ransac_recovers_a_known_motion_the_same_way_every_time(epsom: ObjectDir) -> None:  # noqa: F811
    """A sequence's cloud against itself moved by a known motion: the seeded RANSAC finds the
    motion, and gives bit-identical answers on every call (open3d's did not: which of its
    threads found the winning sample changed the answer)."""
    import dataclasses

    from enroll.align.registration import RegistrationConfig, _ransac

    data = load_object(epsom)[0]
    M = make_T(rot_axis([0.3, -0.5, 0.8], 2.0), [0.03, -0.02, 0.01])
    moved = dataclasses.replace(
        data, points=data.points @ M[:3, :3].T + M[:3, 3], normals=data.normals @ M[:3, :3].T
    )
    config = RegistrationConfig()
    a, b = prepare(moved, config), prepare(data, config)
    first = _ransac(a, b, config)
    assert first, "no hypothesis"
    T = first[0]
    err = inv_T(T) @ inv_T(M)  # T should be M⁻¹ (a is b moved by M)
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 2.0
    assert np.linalg.norm(err[:3, 3]) < 0.004
    for _ in range(3):
        again = _ransac(a, b, config)
        assert len(again) == len(first) and all(np.array_equal(x, y) for x, y in zip(again, first))


def test_plate_level_is_the_depth_bias_over_the_bare_plate() -> None:
    """The plate measured 1 mm near the camera around a 3 mm object that fills most of the
    view: the plate's height is 1 mm (the object's pixels, inside the mask, do not count)."""
    from enroll.align.registration import plate_level
    from enroll.align.views import ViewData

    K, T = _looking_down(0.5)
    depth = np.full((40, 40), 0.499, np.float32)  # bare plate, measured 1 mm near
    depth[:, :26] = 0.497  # the object, 3 mm tall, on 65 % of the pixels
    depth[0, 30:] = 0.0  # a hole: no depth
    mask = np.zeros((40, 40), bool)
    mask[:, :26] = True
    views = tuple(ViewData(K, T, mask, depth) for _ in range(4))
    assert plate_level(views, np.zeros(3)) == pytest.approx(0.001, abs=1e-4)
    # too far from the object (the plate's rim and beyond do not count): nothing measured
    assert plate_level(views, np.array([1.0, 0.0, 0.0])) == 0.0


def _slab_cloud(bias: float) -> tuple[np.ndarray, np.ndarray]:
    """What one sequence sees of a 60 x 20 x 8 mm slab lying on its plate (plate frame,
    centred on the axis): its top and its sides down to 3 mm over the plate (the lowest are
    cut with the plate), each surface measured `bias` outside; points (N, 3), normals."""
    g = np.stack(np.meshgrid(np.arange(-0.03, 0.0301, 0.002), np.arange(-0.01, 0.0101, 0.002)), -1)
    g = g.reshape(-1, 2)
    top = np.concatenate([g, np.full((len(g), 1), 0.008 + bias)], 1)
    pts, nrm = [top], [np.tile([0.0, 0.0, 1.0], (len(top), 1))]
    zs = np.arange(0.003, 0.0081, 0.001)
    for x in np.arange(-0.03, 0.0301, 0.002):
        for y, ny in ((-0.01 - bias, -1.0), (0.01 + bias, 1.0)):
            pts.append(np.stack([np.full(len(zs), x), np.full(len(zs), y), zs], 1))
            nrm.append(np.tile([0.0, ny, 0.0], (len(zs), 1)))
    for y in np.arange(-0.01, 0.0101, 0.002):
        for x, nx in ((-0.03 - bias, -1.0), (0.03 + bias, 1.0)):
            pts.append(np.stack([np.full(len(zs), x), np.full(len(zs), y), zs], 1))
            nrm.append(np.tile([nx, 0.0, 0.0], (len(zs), 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def _prepared_from(points: np.ndarray, normals: np.ndarray, plate_z: float):
    """A Prepared for registration's later steps (no features), with one camera 0.5 m over
    the plate whose mask takes every point and that measured no depth (so the views accept
    every pose that keeps the points over the plate)."""
    from scipy.spatial import cKDTree

    from enroll.align.grid import NearestGrid
    from enroll.align.registration import Prepared, chroma
    from enroll.align.views import ViewData

    K, T = _looking_down(0.5, size_px=80, f_px=200.0)
    view = ViewData(K, T, np.ones((80, 80), bool), np.zeros((80, 80), np.float32))
    grey = chroma(np.full((len(points), 3), 0.5))
    tree = cKDTree(points)
    return Prepared(
        points, normals, points, normals, None, points.mean(0), np.eye(3), points, grey,
        grey, ViewStack((view,), EvidenceConfig()), tree, tree, NearestGrid(points, 0.002, 0.016),
        plate_z,
    )  # fmt: skip


def test_rest_lays_a_turned_over_slab_on_the_plate() -> None:
    """A slab turned over: the two sequences' clouds meet only along the side walls, which
    hold neither the height nor the tilt, and the views accept a few millimetres of both.
    The face each sequence saw rested on the other's plate: `rest` lays it there, at the
    plate's level less both clouds' depth bias (each surface measured 1 mm outside, as the
    bare plate shows: `plate_z`), from 4 mm too high and tilted 1.5°."""
    from enroll.align.registration import RegistrationConfig, rest, score

    bias = 0.001
    pts, nrm = _slab_cloud(bias)
    a = _prepared_from(pts, nrm, bias)
    b = _prepared_from(pts, nrm, bias)
    T_true = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.008])  # turned over about x
    config = RegistrationConfig()
    start = make_T(rot_axis([0.0, 1.0, 0.0], np.radians(1.5)), [0.0, 0.0, 0.004]) @ T_true
    h = rest(score(start, a, b, config, "start"), a, b, config)
    D = h.T_b_a @ inv_T(T_true)
    assert h.source == "start-rest"
    assert np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    assert np.linalg.norm(D[:3, 3]) < 0.0003
    # the same slab the same side up in both: neither saw the other's resting face
    upright = score(make_T(np.eye(3), [0.0, 0.0, 0.002]), a, b, config, "upright")
    assert rest(upright, a, b, config) is upright


def test_rest_gives_way_to_surfaces_that_overlap() -> None:
    """Where the clouds overlap on faces that are not vertical, their pairs hold the height
    and the tilt: a plate level measured 3 mm wrong moves a lumpy object, whose bottom one
    sequence saw, by a fraction of that, not by all of it."""
    import dataclasses

    from enroll.align.registration import RegistrationConfig, rest, score

    a_pts, a_n = _blob(np.random.default_rng(6), 3000)
    b_pts, b_n = _blob(np.random.default_rng(7), 3000)
    keep = b_pts[:, 2] > 0.003  # b lacks its bottom
    a = _prepared_from(a_pts, a_n, 0.003)  # its level says 3 mm lower than the truth
    b = _prepared_from(b_pts[keep], b_n[keep], 0.0)
    config = RegistrationConfig()
    h = rest(score(np.eye(4), a, b, config, "truth"), a, b, config)
    assert h.source == "truth-rest"
    assert np.linalg.norm(h.T_b_a[:3, 3]) < 0.0002
    loose = dataclasses.replace(config, rest_pair_stiffness=0.0)
    h0 = rest(score(np.eye(4), a, b, loose, "truth"), a, b, loose)
    assert np.linalg.norm(h0.T_b_a[:3, 3]) > 0.002
