"""`enroll mesh`: a closed, coloured mesh from a simulated capture, measured against the true mesh;
its record's staleness; the command's one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from rigs import capture_small
from synth_helpers import write_true_alignment

from enroll.cli import main
from enroll.clouds import write_object_clouds
from enroll.dataset import ObjectDir, ObjectRecord, write_json
from enroll.devices.mock import demo_mesh
from enroll.errors import StorageError
from enroll.geometry import make_T, rot_axis
from enroll.mesh import CURRENT, MISSING, STALE, build_mesh, mesh_status, read_mesh
from enroll.mesh.closing import is_closed
from enroll.mesh.colour import weighted_median
from enroll.mesh.quality import SurfaceFigures, compare_surfaces
from enroll.mesh.render import colour_error, render_view
from enroll.scoring import mask_iou
from enroll.synth.source import load_source

OBJECT = "epsom_salts"


def within_bar(f: SurfaceFigures) -> bool:
    """The issue's bars (median <= 0.4 mm, p95 <= 1.2 / 1.5 mm, F-score at 1 mm >= 0.95)."""
    return (
        f.accuracy_median_mm <= 0.4
        and f.completeness_median_mm <= 0.4
        and f.accuracy_p95_mm <= 1.2
        and f.completeness_p95_mm <= 1.5
        and f.fscore >= 0.95
    )


@pytest.fixture(scope="module")
def obj(tmp_path_factory: pytest.TempPathFactory) -> ObjectDir:
    """Two sequences of 6 views (320x240) of the epsom salts, aligned to the truth (mesh frame =
    object frame), with their clouds, and the mesh built from them."""
    o, _, _ = capture_small(tmp_path_factory.mktemp("mesh"), OBJECT, 2, seed=4, views=6)
    write_true_alignment(o.root, OBJECT)
    write_object_clouds(o)
    build_mesh(o)
    return o


def test_a_closed_mesh_lies_on_the_true_surface(obj: ObjectDir) -> None:
    rec = json.loads((obj.path / "mesh.json").read_text())
    assert rec["closed"] and rec["method"] == "poisson" and rec["views"] == 12
    mesh = read_mesh(obj)
    assert is_closed(mesh) and len(mesh.faces) <= 100_000 and len(mesh.faces) == rec["faces"]
    glb = trimesh.load(str(obj.path / "mesh.glb"), force="mesh")
    assert len(glb.faces) == len(mesh.faces)
    figures = compare_surfaces(mesh, demo_mesh(OBJECT))
    assert within_bar(figures), figures
    # two resting poses of a box see all but slivers of it
    assert 0.0 <= rec["unseen_fraction"] < 0.02


def test_the_colour_matches_the_captured_views(obj: ObjectDir) -> None:
    mesh = read_mesh(obj)
    views = load_source(obj.root, OBJECT).views
    errors = []
    for v in views[::3]:
        colour, _, mask = v.load()
        errors.append(
            colour_error(render_view(mesh, v.K, v.width, v.height, v.T_cam_obj), colour, mask)
        )
    assert np.median(errors) <= 12.0, errors
    # the label's colours are kept, not averaged to grey
    assert np.ptp(np.asarray(mesh.visual.vertex_colors)[:, :3], axis=0).max() > 100


def test_changed_clouds_or_a_missing_file_make_the_mesh_stale_or_missing(
    obj: ObjectDir, capsys: pytest.CaptureFixture[str]
) -> None:
    assert mesh_status(obj) == CURRENT
    cloud = obj.sequence(0).path / "cloud.ply"
    data = cloud.read_bytes()
    cloud.write_bytes(data + b"\n")
    try:
        assert mesh_status(obj) == STALE
        assert main(["info", "--root", str(obj.root)]) == 0
        out = capsys.readouterr().out
        assert "stale" in out and f"enroll mesh --object {OBJECT}" in out
    finally:
        cloud.write_bytes(data)
    assert mesh_status(obj) == CURRENT
    record = obj.path / "mesh.json"
    saved = record.read_bytes()
    record.unlink()
    try:
        assert mesh_status(obj) == STALE  # a mesh without its record is not trusted
    finally:
        record.write_bytes(saved)
    ply = obj.path / "mesh.ply"
    kept = ply.read_bytes()
    ply.unlink()
    try:
        assert mesh_status(obj) == MISSING
        with pytest.raises(StorageError, match="missing"):
            read_mesh(obj)
    finally:
        ply.write_bytes(kept)
    assert mesh_status(obj) == CURRENT


def test_a_changed_symmetry_makes_the_mesh_stale(obj: ObjectDir) -> None:
    path = obj.path / "alignment.json"
    good = path.read_text()
    assert mesh_status(obj) == CURRENT
    d = json.loads(good)
    d["symmetry"] = {"continuous": [{"axis": [0, 0, 1]}], "discrete": []}
    write_json(path, d)
    try:
        assert mesh_status(obj) == STALE
    finally:
        path.write_text(good)
    assert mesh_status(obj) == CURRENT


def test_the_weighted_median_passes_a_highlight_by() -> None:
    # one vertex seen in five views, two of them on the lamp's highlight; another seen once
    idx = np.array([0, 0, 0, 0, 0, 1])
    rgb = np.array(
        [[90, 40, 20], [250, 250, 250], [92, 41, 22], [255, 255, 255], [88, 39, 19], [7, 8, 9]],
        float,
    )
    w = np.array([0.9, 0.3, 0.8, 0.3, 0.7, 1.0])
    out = weighted_median(idx, rgb, w, 3)
    np.testing.assert_array_equal(out[0], [90, 40, 20])
    np.testing.assert_array_equal(out[1], [7, 8, 9])
    assert np.isnan(out[2]).all()
    # weights count: heavy highlights win
    out = weighted_median(idx, rgb, np.array([0.1, 0.9, 0.1, 0.9, 0.1, 1.0]), 2)
    assert out[0, 0] >= 250


def test_mesh_command_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["mesh", "--object", OBJECT, "--root", str(tmp_path)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "not enrolled" in err and "Traceback" not in err and err.count("error:") == 1
    ObjectDir(tmp_path, OBJECT).write_record(ObjectRecord(OBJECT, 1))
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "capture it first" in err and "Traceback" not in err and err.count("error:") == 1


def _read_ply_faces_mm(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices mm, colours, faces) of an ASCII PLY as bop_toolkit's inout.load_ply parses it
    (x y z nx ny nz red green blue, then 'element face' rows '3 a b c')."""
    lines = path.read_text().splitlines()
    n = next(int(x.split()[2]) for x in lines if x.startswith("element vertex"))
    f = next(int(x.split()[2]) for x in lines if x.startswith("element face"))
    assert "property list uchar int vertex_indices" in lines
    start = lines.index("end_header") + 1
    v = np.array([[float(t) for t in r.split()] for r in lines[start : start + n]])
    faces = np.array([[int(t) for t in r.split()] for r in lines[start + n : start + n + f]])
    assert len(faces) and (faces[:, 0] == 3).all()
    return v[:, :3], v[:, 6:9], faces[:, 1:]


def _true_silhouette(mesh: trimesh.Trimesh, K: np.ndarray, T_cam_obj: np.ndarray, w: int, h: int):
    """The true mesh at the true pose, ray-cast by open3d's own pinhole rays (not enroll's)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(T_cam_obj), w, h
    )
    return np.isfinite(scene.cast_rays(rays)["t_hit"].numpy())


def test_the_bop_export_s_model_is_the_mesh_and_mask_its_silhouette(
    obj: ObjectDir, tmp_path: Path
) -> None:
    from enroll.dataset import read_png
    from enroll.export.bop import REAL_SPLIT, export_bop

    out = tmp_path / "bop"
    export_bop(obj.root, OBJECT, out)
    mesh = read_mesh(obj)
    for folder in ("models", "models_eval"):
        v, rgb, faces = _read_ply_faces_mm(out / folder / "obj_000001.ply")
        assert len(faces) == len(mesh.faces) and faces.max() < len(v)
        np.testing.assert_allclose(v, mesh.vertices * 1000.0, atol=1e-3)  # millimetres
        np.testing.assert_array_equal(rgb, np.asarray(mesh.visual.vertex_colors)[:, :3])
    truth_mesh = demo_mesh(OBJECT)
    ious = []
    for s in (0, 1):
        scene = out / REAL_SPLIT / f"{s:06d}"
        truth = obj.sequence(s).load_ground_truth()["views"]
        cams = json.loads((scene / "scene_camera.json").read_text())
        captured = obj.sequence(s).record().views
        for im in range(len(truth)):
            K = np.reshape(cams[str(im)]["cam_K"], (3, 3))
            full = read_png(scene / "mask" / f"{im:06d}_000000.png") > 0
            visib = read_png(scene / "mask_visib" / f"{im:06d}_000000.png") > 0
            T = np.array(truth[im]["T_cam_obj"])
            ious.append(mask_iou(full, _true_silhouette(truth_mesh, K, T, *full.shape[::-1])))
            # mask_visib: the capture's mask within the mesh's silhouette (BOP's visible part
            # lies within mask/), which leaves out only the mask's rim beyond it
            seen = obj.sequence(s).load_mask(captured[im])
            np.testing.assert_array_equal(visib, seen & full)
            assert (seen & ~full).sum() < 0.02 * seen.sum()
    assert min(ious) >= 0.97, ious


# last: it leaves the module's mesh stale


def test_a_pose_turned_3_degrees_makes_the_mesh_stale_and_fail_the_bar(obj: ObjectDir) -> None:
    path = obj.path / "alignment.json"
    good = path.read_text()
    d = json.loads(good)
    T = np.array(d["sequences"]["seq_001"]["T_obj_plate"])
    d["sequences"]["seq_001"]["T_obj_plate"] = (
        make_T(rot_axis([1, 0, 0], np.deg2rad(3.0)), np.zeros(3)) @ T
    ).tolist()
    write_json(path, d)
    try:
        assert mesh_status(obj) == STALE
        with pytest.raises(
            StorageError, match=f"stale .*alignment changed.*enroll mesh --object {OBJECT}"
        ):
            read_mesh(obj)
        assert build_mesh(obj).closed and mesh_status(obj) == CURRENT
        assert not within_bar(compare_surfaces(read_mesh(obj), demo_mesh(OBJECT)))
    finally:
        path.write_text(good)
    # built from the turned pose, the mesh is stale again once the pose is put back
    assert mesh_status(obj) == STALE


def test_a_hidden_vertex_takes_no_colour_from_the_surface_in_front() -> None:
    """Two boxes on the camera's axis, the near one red, the far one blue (the camera sees only
    red): the far box's front vertices face the camera inside the mask but are hidden."""
    from types import SimpleNamespace

    from enroll.mesh.colour import vertex_colours

    near = trimesh.creation.box((0.04, 0.04, 0.01))
    near.apply_translation([0, 0, 0.05])
    far = trimesh.creation.box((0.03, 0.03, 0.01))
    both = trimesh.util.concatenate([near, far])
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    # camera 0.3 m up the object's z, looking down -z
    T_cam_obj = make_T(np.diag([1.0, -1.0, -1.0]), [0, 0, 0.3])
    image = np.zeros((120, 160, 3), np.uint8)
    image[...] = (200, 0, 0)
    depth = np.full((120, 160), round(0.245 / 0.000125), np.uint16)  # the near box's top
    view = SimpleNamespace(
        K=K, width=160, height=120, depth_scale=0.000125, T_cam_obj=T_cam_obj,
        load=lambda: (image, depth, np.ones((120, 160), bool)),
    )  # fmt: skip
    colours, seen, measured = vertex_colours(both, [view], mask_erode_px=0)
    n_near = len(near.vertices)
    top_far = np.arange(n_near, len(both.vertices))[both.vertices[n_near:, 2] > 0]
    top_near = np.nonzero(both.vertices[:n_near, 2] > 0.05)[0]
    assert seen[top_near].all() and measured[top_near].all()
    assert not seen[top_far].any() and not measured[top_far].any()


def test_closing_fills_a_cut_rim_and_keeps_every_large_piece() -> None:
    from enroll.mesh.closing import clean, close_holes

    # an open tube (a surface cut by Poisson's bounding box looks like this): both rims closed
    tube = trimesh.creation.cylinder(radius=0.02, height=0.05, sections=32)
    side = np.abs(tube.face_normals[:, 2]) < 0.5
    open_tube = trimesh.Trimesh(tube.vertices, tube.faces[side], process=True)
    assert not open_tube.is_watertight
    closed = close_holes(open_tube)
    assert is_closed(closed)
    assert closed.volume == pytest.approx(np.pi * 0.02**2 * 0.05, rel=0.02)
    # a dumbbell whose bar no view measured: two weights kept, a noise bubble dropped
    a = trimesh.creation.icosphere(3, 0.03)
    b = trimesh.creation.icosphere(3, 0.03)
    b.apply_translation([0.12, 0, 0])
    bubble = trimesh.creation.icosphere(1, 0.002)
    bubble.apply_translation([0.06, 0.05, 0])
    parts = trimesh.util.concatenate([a, b, bubble])
    kept = clean(parts.vertices, parts.faces)
    assert is_closed(kept) and len(kept.split(only_watertight=False)) == 2
    assert len(kept.faces) == len(a.faces) + len(b.faces)
