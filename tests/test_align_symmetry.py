"""The symmetry spec (parsing, group elements, JSON) and detection on synthetic models."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.align.symmetry import detect
from enroll.errors import InvalidInputError
from enroll.geometry import rot_axis, rotation_angle
from enroll.symmetry import SymmetrySpec


def test_parse_and_group_elements() -> None:
    s = SymmetrySpec.parse("z:continuous,x:2")
    assert s.axis().tolist() == [0, 0, 1] and len(s.discrete) == 1
    assert rotation_angle(np.array(s.discrete[0]) @ rot_axis([1, 0, 0], np.pi).T) < 1e-9
    assert len(SymmetrySpec.parse("z:4").discrete) == 3
    assert len(SymmetrySpec.parse("z:2, x:2").discrete) == 3  # the Klein four-group
    assert SymmetrySpec.parse("none").is_none and SymmetrySpec.parse("").is_none
    assert len(SymmetrySpec.parse("0 0 1:3").discrete) == 2
    back = SymmetrySpec.from_json(SymmetrySpec.parse("z:6,x:2").to_json())
    assert len(back.discrete) == 11
    # the short form names as few axes as make the group again
    assert back.describe() == "z:6,x:2"
    assert SymmetrySpec.parse("x:2,z:4").describe() == "z:4,x:2"


@pytest.mark.parametrize("spec", ["z:3,x:2", "x:5", "y:3", "0 0.6 0.8:3", "z:continuous,y:2"])
def test_describe_names_each_axis_it_turns_about(spec: str) -> None:
    """The short form reads an axis off each group element (its quaternion's vector part):
    groups whose axes a mixed-up component would move elsewhere give their own spec back."""
    assert SymmetrySpec.parse(spec).describe() == spec


@pytest.mark.parametrize(
    "bad, word",
    [
        ("z", "AXIS:KIND"),
        ("w:2", "axis"),
        ("z:1", "whole number"),
        ("z:c,x:c", "at most one"),
        ("z:2,0 0.3 1:2", "finite"),
    ],
)
def test_parse_errors_name_the_item(bad: str, word: str) -> None:
    with pytest.raises(InvalidInputError, match=word):
        SymmetrySpec.parse(bad)


def test_json_errors_name_the_field() -> None:
    with pytest.raises(InvalidInputError, match=r"discrete\[0\]"):
        SymmetrySpec.from_json({"discrete": [np.diag([1.0, 1, -1, 1]).tolist()]})
    with pytest.raises(InvalidInputError, match=r"continuous\[0\]"):
        SymmetrySpec.from_json({"continuous": [{"axis": [0, 0]}]})


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-0.2, 0.2), st.booleans())
def test_distance_modulo_continuous_and_flip(theta: float, tilt: float, flip: bool) -> None:
    s = SymmetrySpec.parse("z:continuous,x:2")
    R = rot_axis([0, 0, 1], theta) @ (rot_axis([1, 0, 0], np.pi) if flip else np.eye(3))
    E = rot_axis([0, 1, 0], tilt)
    # (arccos near 0 is good to about 1e-5 degrees)
    assert abs(s.distance_deg(np.eye(3), E @ R) - np.degrees(abs(tilt))) < 1e-4
    # without symmetry the distance is the plain rotation angle
    assert (
        abs(SymmetrySpec().distance_deg(np.eye(3), E @ R) - np.degrees(rotation_angle(E @ R)))
        < 1e-6
    )


def _sampled(mesh: trimesh.Trimesh, n: int = 20000):
    p, f = trimesh.sample.sample_surface_even(mesh, n, seed=0)
    return np.asarray(p), mesh.face_normals[f]


def test_detect_finds_a_cylinder_and_a_box_and_nothing_on_an_l_shape() -> None:
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.16, sections=128)
    R = rot_axis([1, 1, 0], 0.7)  # not along any frame axis
    p, n = _sampled(cyl)
    det = detect(p @ R.T + 0.1, n @ R.T)
    assert det.spec.axis() is not None and len(det.spec.discrete) == 1
    assert abs(abs(float(det.axes[:, 2] @ (R @ [0, 0, 1]))) - 1) < 1e-3

    box = trimesh.creation.box(extents=(0.15, 0.10, 0.04))
    p, n = _sampled(box)
    det = detect(p, n)
    assert det.spec.axis() is None and len(det.spec.discrete) == 3

    from enroll.devices.mock import demo_mesh

    p, n = _sampled(demo_mesh("utility_brush"))  # handle on one side: no turn maps it onto itself
    assert detect(p, n).spec.is_none


def test_a_small_handle_breaks_the_turns_about_a_mugs_axis() -> None:
    """A 4 mm handle on a 8 cm cylinder is about 6 % of its surface: a turn about the axis moves
    that much off the model, which no scan's rim or noise does (true symmetries of the demo
    models leave under 4 % off). Left: the half-turn about the axis through the handle."""
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=128)
    handle = trimesh.creation.torus(major_radius=0.015, minor_radius=0.004)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.049, 0, 0])
    mug = trimesh.util.concatenate([cyl, handle])
    p, n = _sampled(mug)
    p = p + np.random.default_rng(1).normal(0, 0.0004, p.shape)  # scan noise
    R = rot_axis([1, 1, 0], 0.7)
    det = detect(p @ R.T, n @ R.T)
    assert det.spec.axis() is None and len(det.spec.discrete) == 1
    # the one left is the half-turn about the handle's direction (x before R), not about the
    # other principal axes (90 deg away); the frame's axes are the scan's principal axes
    (E,) = det.spec.discrete
    F = det.axes @ np.asarray(E) @ det.axes.T  # in the points' frame
    assert rotation_angle(F @ (R @ rot_axis([1, 0, 0], np.pi) @ R.T).T) < np.radians(15)


def test_a_hole_the_views_did_not_measure_keeps_a_cylinders_axis() -> None:
    """A roll of shiny foil is measured on a fraction of its pixels: its scan has holes, and
    a turn about its axis moves points of the scan into them, off the model (7 to 14 % of
    it here, more than a mug's handle). Where the views measured nothing, they do not count; a handle
    turned into the air, which the views saw through, still does."""
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=128)
    p, n = _sampled(cyl)
    p = p + np.random.default_rng(1).normal(0, 0.0004, p.shape)  # scan noise

    def in_hole(q: np.ndarray) -> np.ndarray:
        ang = np.degrees(np.arctan2(q[:, 1], q[:, 0]))
        return (np.hypot(q[:, 0], q[:, 1]) > 0.03) & (ang > 0) & (ang < 80) & (q[:, 2] > -0.03)

    keep = ~in_hole(p)
    p, n = p[keep], n[keep]
    assert detect(p, n).spec.axis() is None  # the hole breaks the turns
    det = detect(p, n, refuted=lambda q: ~in_hole(q))
    assert det.spec.axis() is not None
    assert abs(abs(det.axes[:, 2] @ [0.0, 0.0, 1.0]) - 1.0) < 0.01
    # the mug: its handle turned lands where the views measured the plate behind it
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=128)
    handle = trimesh.creation.torus(major_radius=0.015, minor_radius=0.004)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.049, 0, 0])
    p, n = _sampled(trimesh.util.concatenate([cyl, handle]))
    p = p + np.random.default_rng(1).normal(0, 0.0004, p.shape)
    assert detect(p, n, refuted=lambda q: np.ones(len(q), bool)).spec.axis() is None


def test_with_the_views_a_small_part_where_they_saw_nothing_breaks_the_turns() -> None:
    """A knob on a cylinder's side (3 % of the surface): without the views, the share of points
    a turn moves off the model must allow for a scan's holes (`max_off_surface`), and the knob
    passes for one; where the views refute a surface at the knob's turned places, a far smaller
    share (`max_refuted`) breaks the turns about the axis, and the half-turn about the knob's
    own direction is what is left."""
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=128)
    knob = trimesh.creation.icosphere(subdivisions=3, radius=0.008)
    knob.apply_translation([0.04, 0.0, 0.0])
    p, n = _sampled(trimesh.util.concatenate([cyl, knob]))
    p = p + np.random.default_rng(1).normal(0, 0.0004, p.shape)
    assert detect(p, n).spec.axis() is not None
    det = detect(p, n, refuted=lambda q: np.ones(len(q), bool))
    assert det.spec.axis() is None and len(det.spec.discrete) == 1
    assert abs(abs(det.axes[:, 2] @ [1.0, 0.0, 0.0]) - 1.0) < 0.05  # the knob's direction


@pytest.mark.parametrize("turn", [0.5, 1.3, 2.2])
def test_a_scan_sampled_unevenly_along_its_axis_keeps_its_flip(turn: float) -> None:
    """A foil roll's shiny half is measured on fewer pixels than its paper half: the scan's
    centroid slides along the roll's axis, and a half-turn about a perpendicular axis through
    it puts each end centimetres past the other (a cylinder turned about the wrong centre
    cannot slide back). The box's centre is the roll's."""
    roll = trimesh.creation.cylinder(radius=0.03, height=0.26, sections=128)
    p, n = _sampled(roll)
    p = p + np.random.default_rng(1).normal(0, 0.0004, p.shape)
    sparse = (p[:, 2] > 0.0) & (np.random.default_rng(2).random(len(p)) < 0.7)
    p, n = p[~sparse], n[~sparse]
    R = rot_axis([1, 2, 0], turn)
    det = detect(p @ R.T, n @ R.T)
    assert det.spec.axis() is not None and len(det.spec.discrete) == 1  # z:continuous and a flip


def test_synthesis_reads_symmetries_without_scipy() -> None:
    """`enroll synthesize` reads every alignment.json (its symmetry too) in the main process
    before a worker starts; scipy.spatial alone took 0.4 s of that to import."""
    code = (
        "import sys; import enroll.synth.run, enroll.synth.source, enroll.align.state;"
        "from enroll.symmetry import SymmetrySpec;"
        "s = SymmetrySpec.parse('z:continuous,x:2'); s.describe();"
        "list(SymmetrySpec.from_json(s.to_json()).candidates_near(s.discrete_rotations()[1]));"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
