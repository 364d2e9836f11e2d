"""The object frame and the symmetry are one thing seen from two sides: when a frame button
(or the object gizmo) moves the frame, the symmetry is expressed in the new frame, so every
saved symmetry element still maps the saved model onto itself; Undo restores both. The
conjugation itself is checked on random frames and specs (hypothesis)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from test_align_capture import small_capture

from enroll.align.auto import center_frame, principal_axes_frame, run_auto, z_up_frame
from enroll.align.save import save_alignment
from enroll.align.state import (
    ALIGNMENT_FILE,
    AlignmentState,
    on_axes,
    read_alignment_file,
    restore,
)
from enroll.align.views import SequenceData, load_object
from enroll.clouds import MODEL_FILE
from enroll.dataset import ObjectDir
from enroll.errors import InvalidInputError
from enroll.geometry import R_from_quat, inv_T, make_T, rot_axis, rotation_angle
from enroll.symmetry import SymmetrySpec

# ---------------------------------------------------------------- the conjugation

unit = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2)
kinds = st.sampled_from(["none", "cont", "cont+flip", "fold", "fold+flip"])


def _spec(kind: str, n: int, R0: np.ndarray) -> tuple[SymmetrySpec, np.ndarray]:
    """A spec about R0's z (continuous or n-fold), with or without the flip about R0's x, and
    (3, k) the directions it keeps fixed, worked out by hand: all, its axis, or none."""
    z, x = R0[:, 2], R0[:, 0]
    cont = [z] if kind.startswith("cont") else []
    gens = [rot_axis(z, 2 * np.pi / n)] if kind.startswith("fold") else []
    if kind.endswith("flip"):
        gens.append(rot_axis(x, np.pi))
    fixed = np.eye(3) if kind == "none" else (np.zeros((3, 0)) if "flip" in kind else z[:, None])
    return SymmetrySpec.from_generators(cont, gens), fixed


@settings(max_examples=150, deadline=None)
@given(kinds, st.integers(2, 6), unit, unit, st.tuples(*[st.floats(-0.3, 0.3)] * 3))
def test_a_moved_element_on_moved_points_is_the_moved_image_of_the_old_one(
    kind: str, n: int, q0: tuple, q: tuple, c: tuple
) -> None:
    spec, F = _spec(kind, n, R_from_quat(np.array(q0) / np.linalg.norm(q0)))
    R = R_from_quat(np.array(q) / np.linalg.norm(q))
    # the old origin may land anywhere on the (moved) axes: its new place is T_new_old's t
    t = R @ (F @ np.array(c)[: F.shape[1]])
    T = make_T(R, t)
    new = spec.moved(T)
    B = new.fixed_directions()
    np.testing.assert_allclose(B @ B.T, (R @ F) @ (R @ F).T, atol=1e-9)
    p = np.random.default_rng(0).uniform(-0.1, 0.1, (40, 3))
    p_new = p @ R.T + t
    old_el, new_el = spec.elements(8), new.elements(8)
    assert len(old_el) == len(new_el)
    for G in old_el:
        want = (p @ G.T) @ R.T + t  # the old element's result, moved
        err = min(np.abs(p_new @ H.T - want).max() for H in new_el)
        assert err < 1e-9, (kind, n, err)
    # and the spec's text and JSON forms carry the moved axes (they parse back the same group)
    again = SymmetrySpec.from_json(new.to_json())
    assert len(again.discrete) == len(new.discrete) and len(again.continuous) == len(new.continuous)


@settings(max_examples=80, deadline=None)
@given(st.sampled_from(["cont", "cont+flip", "fold", "fold+flip"]), unit, unit, unit)
def test_an_origin_off_the_axes_is_refused_and_on_axes_puts_it_back(
    kind: str, q0: tuple, q: tuple, d: tuple
) -> None:
    R0 = R_from_quat(np.array(q0) / np.linalg.norm(q0))
    spec, F = _spec(kind, 3, R0)
    R = R_from_quat(np.array(q) / np.linalg.norm(q))
    off = np.array(d[:3]) - F @ (F.T @ np.array(d[:3]))  # across the axes
    if np.linalg.norm(off) < 1e-3:
        return
    off *= 0.01 / np.linalg.norm(off)  # 1 cm
    with pytest.raises(InvalidInputError, match="leave the symmetry axes"):
        spec.moved(make_T(R, R @ off))
    # a frame asked for with its origin off the axes: moved onto them, the nearest point
    T_old = make_T(R0.T, np.array([0.1, -0.2, 0.05]))
    along = F @ np.full(F.shape[1], 0.02)
    asked = make_T(R, T_old[:3, 3] + T_old[:3, :3] @ (off + along))
    got = on_axes(spec, T_old, asked)
    np.testing.assert_allclose(got[:3, :3], R)
    np.testing.assert_allclose(got[:3, 3], T_old[:3, 3] + T_old[:3, :3] @ along, atol=1e-12)
    spec.moved(inv_T(got) @ T_old)  # no error


# ---------------------------------------------------------------- the state, each button

Button = Callable[[list[SequenceData], AlignmentState], np.ndarray]
BUTTONS: dict[str, Button] = {
    "Origin at centre": lambda d, s: center_frame(d, s, s.snapshot.T_ref_obj[:3, :3]),
    "Principal axes": principal_axes_frame,
    "Z up": lambda d, s: z_up_frame(s.snapshot.T_ref_obj),
    # the object gizmo dragged: turned 30 degrees about a slanted axis and shifted
    "gizmo": lambda d, s: (
        s.snapshot.T_ref_obj
        @ make_T(rot_axis(np.array([1.0, 1.0, 0.0]), np.radians(30)), np.array([0.02, -0.01, 0.03]))
    ),
}


def symmetry_error_mm(obj: ObjectDir) -> float:
    """The worst, over the saved symmetry's elements (8 turns about a continuous axis), of the
    median distance from a model.ply point turned by it to the nearest model point (mm)."""
    spec = read_alignment_file(obj.path / ALIGNMENT_FILE).symmetry
    p = np.asarray(o3d.io.read_point_cloud(str(obj.path / MODEL_FILE)).points)
    tree = cKDTree(p)
    worst = 0.0
    for G in spec.elements(8)[1:]:
        dist, _ = tree.query(p @ G.T)
        worst = max(worst, float(np.median(dist)) * 1e3)
    return worst


@pytest.fixture(scope="module")
def weight(tmp_path_factory: pytest.TempPathFactory) -> tuple[ObjectDir, dict[str, bytes]]:
    """hand_weight, aligned by `align --auto` (z:continuous,x:2 about its bar), and the
    alignment.json and model.ply it saved, for each test to start from."""
    obj = small_capture(tmp_path_factory, "hand_weight")
    run_auto(obj)
    return obj, {f: (obj.path / f).read_bytes() for f in (ALIGNMENT_FILE, MODEL_FILE)}


@pytest.mark.parametrize("button", list(BUTTONS))
def test_each_frame_button_saves_a_symmetry_the_model_keeps(
    weight: tuple[ObjectDir, dict[str, bytes]], button: str
) -> None:
    obj, saved = weight
    for name, content in saved.items():  # the same start for every button
        (obj.path / name).write_bytes(content)
    data = load_object(obj)
    state = AlignmentState([d.name for d in data], data[0].name, obj.path)
    state.autosave_enabled = False
    restore(state)
    before = state.snapshot
    assert before.symmetry.describe() == "z:continuous,x:2"
    assert symmetry_error_mm(obj) <= 2.0
    state.set_object_frame(BUTTONS[button](data, state))
    save_alignment(obj, state)
    moved = state.snapshot
    assert symmetry_error_mm(obj) <= 2.0, (button, moved.symmetry.describe())
    turned = np.degrees(rotation_angle(moved.T_ref_obj[:3, :3].T @ before.T_ref_obj[:3, :3]))
    if button != "Origin at centre":  # the others turn the frame off the bar
        assert turned > 10.0, (button, turned)
    # Undo: the frame and the symmetry, both
    assert state.undo()
    np.testing.assert_array_equal(state.snapshot.T_ref_obj, before.T_ref_obj)
    assert state.snapshot.symmetry == before.symmetry


# ---------------------------------------------------------------- the one margin


def test_the_margin_is_to_the_best_answer_the_symmetry_does_not_make_the_same() -> None:
    """margin_modulo, the one margin the app and --auto save and warn by: a symmetric twin is
    no runner-up, a stepped-to hypothesis gets its own margin, and moving the frame with its
    symmetry changes nothing."""
    from enroll.align.auto import fits_modulo, margin_modulo
    from enroll.align.registration import Hypothesis, Registration

    T_ref_obj = make_T(rot_axis(np.array([1.0, 0.0, 0.0]), 0.4), np.array([0.1, 0.0, 0.05]))

    def turned(axis: list[float], angle: float, score: float) -> Hypothesis:
        # the object turned about its own axis (through its origin), seen in the ref frame
        M = T_ref_obj @ make_T(rot_axis(np.array(axis), angle), np.zeros(3)) @ inv_T(T_ref_obj)
        return Hypothesis(M, (1.0 - score) / 3.0, 0.0, 0.5, 0.001, "test")

    hs = (turned([0, 0, 1], 0.0, 1.0), turned([0, 0, 1], np.pi, 0.99), turned([1, 0, 0], 1.5, 0.5))
    assert [round(h.score, 6) for h in hs] == [1.0, 0.99, 0.5]
    r = Registration(hs[0], hs, 0.0)
    z2, none = SymmetrySpec.parse("z:2"), SymmetrySpec()
    assert margin_modulo(r, z2, T_ref_obj) == pytest.approx(0.5)  # the twin is no runner-up
    assert margin_modulo(r, none, T_ref_obj) == pytest.approx(0.01)
    assert margin_modulo(r, z2, T_ref_obj, chosen=1) == pytest.approx(0.49)
    assert margin_modulo(r, none, T_ref_obj, chosen=1) == pytest.approx(-0.01)
    assert margin_modulo(r, z2, T_ref_obj, chosen=2) == pytest.approx(-0.5)
    # the frame turned and slid along the axis, the symmetry with it: the same margins
    T_new_old = make_T(rot_axis(np.array([0.3, -1.0, 0.2]), 1.1), np.zeros(3))
    T_new_old[:3, 3] = T_new_old[:3, :3] @ np.array([0.0, 0.0, 0.03])
    moved = z2.moved(T_new_old)
    for i in range(3):
        assert margin_modulo(r, moved, T_ref_obj @ inv_T(T_new_old), i) == pytest.approx(
            margin_modulo(r, z2, T_ref_obj, i)
        )
    state = AlignmentState(["a", "b"], "a")
    state.set_frame_and_symmetry(T_ref_obj, z2)
    fit = fits_modulo({"b": r}, state, chosen={"b": 1})["b"]
    assert fit.margin == pytest.approx(0.49) and fit.fitness == hs[1].fitness
