"""Per-sequence clouds and the model cloud: synthetic unit checks, then the simulated rig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from rigs import capture_small

from enroll.clouds import (
    Alignment,
    CloudConfig,
    backproject,
    fuse,
    model_cloud,
    read_alignment,
    read_cloud,
    sequence_cloud,
    valid_pixels,
    view_cloud,
    write_cloud,
    write_model_cloud,
    write_sequence_cloud,
)
from enroll.dataset import ObjectDir, SequenceDir, write_json
from enroll.devices.base import Intrinsics
from enroll.devices.mock import demo_mesh
from enroll.errors import EnrollError, StorageError
from enroll.geometry import T_cam_plate, inv_T, make_T, rot_axis, transform_points
from enroll.scoring import mesh_scene, surface_distances

INTR = Intrinsics(160, 120, 140.0, 140.0, 79.5, 59.5)


# ---------------------------------------------------------------- synthetic


def test_backproject_inverts_the_projection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 0.8, (INTR.height, INTR.width)).astype(np.float32)
    valid = rng.random(depth.shape) > 0.5
    p, vu = backproject(depth, valid, INTR)
    assert p.shape == (valid.sum(), 3)
    uvw = p @ INTR.K.T
    np.testing.assert_allclose(uvw[:, :2] / uvw[:, 2:], vu[:, ::-1], atol=1e-6)
    np.testing.assert_allclose(p[:, 2], depth[valid], rtol=1e-6)


def test_valid_pixels_drop_the_mask_rim_missing_depth_and_depth_jumps() -> None:
    depth = np.full((INTR.height, INTR.width), 0.5, np.float32)
    depth[:, 40:] = 0.6  # a 10 cm step
    depth[10, 10] = np.nan
    mask = np.zeros(depth.shape, bool)
    mask[5:55, 5:75] = True
    cfg = CloudConfig(mask_erode_px=2)
    v = valid_pixels(depth, mask, cfg)
    assert not v[5:7].any() and not v[:, 73:].any() and not v[55:].any()  # eroded rim
    assert v[20, 20] and v[20, 60]
    assert not v[20, 39] and not v[20, 40]  # either side of the jump
    assert not v[10, 10] and v[9, 9]  # missing depth; its neighbours are kept
    loose = valid_pixels(depth, mask, CloudConfig(mask_erode_px=0, max_depth_jump_m=0.0))
    assert loose[5, 5] and loose[20, 40]


def _cube_view(T_cam_obj: np.ndarray, size: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """Depth (m) and mask of a cube rendered by raycasting, at INTR."""
    box = o3d.geometry.TriangleMesh.create_box(size, size, size).translate([-size / 2] * 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box).transform(T_cam_obj))
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    dirs = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)], -1)
    rays = np.concatenate([np.zeros_like(dirs), dirs], -1).reshape(-1, 6).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(u.shape)
    hit = np.isfinite(t)
    return np.where(hit, t, np.nan).astype(np.float32), hit  # z = t since dir has z = 1


def _cube_on_plate() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 6 cm cube 4 cm off the plate's axis, the plate turned by 0.7 rad, seen from 0.4 m at
    45 degrees: colour (H, W, 3) (red 200), depth (H, W) m, mask (H, W), T_plate_cam (4, 4).
    The cube's centre is at (0.04, 0, 0.03) in the plate frame."""
    e = np.deg2rad(45)
    c = np.array([0.0, -0.4 * np.cos(e), 0.4 * np.sin(e)])
    z = -c / np.linalg.norm(c)
    x = np.array([1.0, 0, 0])
    T_table_cam = make_T(np.column_stack([x, np.cross(z, x), z]), c)
    T_cam_table = inv_T(T_table_cam)
    # the cube 4 cm off the axis, then the plate turned by 0.7 rad: written out by hand, so a
    # wrong plate transform in view_cloud cannot cancel against the same one in the rendering
    theta = 0.7
    c, s = np.cos(theta), np.sin(theta)
    T_table_cube = np.array(
        [[c, -s, 0.0, 0.04 * c], [s, c, 0.0, 0.04 * s], [0.0, 0.0, 1.0, 0.03], [0, 0, 0, 1.0]]
    )
    depth, mask = _cube_view(T_cam_table @ T_table_cube)
    color = np.zeros((*depth.shape, 3), np.uint8)
    color[..., 0] = 200
    return color, depth, mask, inv_T(T_cam_plate(T_cam_table, theta))


def test_view_cloud_is_in_the_plate_frame_with_outward_normals() -> None:
    color, depth, mask, T_plate_cam = _cube_on_plate()
    pcd = view_cloud(color, depth, mask, INTR, T_plate_cam, CloudConfig(mask_erode_px=1))
    p = np.asarray(pcd.points)
    assert len(p) > 50
    # On the cube's surface (|coordinate| = 3 cm on some axis, within 3 cm on the others).
    q = p - [0.04, 0, 0.03]
    np.testing.assert_allclose(np.abs(q).max(axis=1), 0.03, atol=1e-4)
    # Normals point away from the cube's centre, towards the camera.
    n = np.asarray(pcd.normals)
    assert np.mean(np.sum(n * q, axis=1) > 0) > 0.95
    np.testing.assert_allclose(np.asarray(pcd.colors)[:, 0], 200 / 255)


def test_a_view_with_two_points_keeps_the_fused_cloud_s_normals() -> None:
    """A dark face gives a view a stray pixel or two, too few to fit a normal. The view must
    still carry normals (towards its camera): open3d's `+=` drops every normal of a cloud that
    adds one without, and a domino standing on edge had its fused cloud's normals re-estimated
    facing either way."""
    color, depth, mask, T_plate_cam = _cube_on_plate()
    full = view_cloud(color, depth, mask, INTR, T_plate_cam, CloudConfig(mask_erode_px=1))
    ys, xs = np.nonzero(mask)
    few_mask = np.zeros_like(mask)
    for i in (len(ys) // 3, 2 * len(ys) // 3):  # two pixels, centimetres apart
        few_mask[ys[i], xs[i]] = True
    few = view_cloud(color, depth, few_mask, INTR, T_plate_cam, CloudConfig(mask_erode_px=0))
    p = np.asarray(few.points)
    assert len(p) == 2 and few.has_normals()
    to_cam = T_plate_cam[:3, 3] - p
    np.testing.assert_allclose(
        np.asarray(few.normals), to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    )
    fused = fuse([full, few], CloudConfig())
    assert fused.has_normals()
    q = np.asarray(fused.points) - [0.04, 0, 0.03]
    assert np.mean(np.sum(np.asarray(fused.normals) * q, axis=1) > 0) > 0.95


def test_fuse_merges_duplicates_and_drops_outliers() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(-0.05, 0.05, (3000, 3))
    clouds = []
    for _ in range(3):
        c = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(base + rng.normal(0, 1e-4, base.shape))
        )
        clouds.append(c)
    stray = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[1.0, 1.0, 1.0]]))
    fused = fuse(clouds + [stray], CloudConfig(voxel_m=0.01))
    p = np.asarray(fused.points)
    assert len(p) < 3000 and np.abs(p).max() < 0.06


def test_cloud_ply_is_float32_with_uchar_colours(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(10, 3))))
    c.colors = o3d.utility.Vector3dVector(rng.integers(0, 256, (10, 3)) / 255.0)
    c.normals = o3d.utility.Vector3dVector(rng.normal(size=(10, 3)))
    path = write_cloud(tmp_path / "c.ply", c)
    header = path.read_bytes()[:400].split(b"end_header")[0].decode()
    assert "property float x" in header and "property float nx" in header
    assert "property uchar red" in header and "double" not in header
    back = read_cloud(path)
    np.testing.assert_allclose(np.asarray(back.points), np.asarray(c.points), atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.colors), np.asarray(c.colors), atol=1e-9)
    with pytest.raises(StorageError):
        read_cloud(tmp_path / "missing.ply")


def test_alignment_json_is_validated(tmp_path: Path) -> None:
    obj = ObjectDir(tmp_path, "thing")
    obj.path.mkdir()
    with pytest.raises(EnrollError, match="not aligned"):
        read_alignment(obj)
    T = make_T(rot_axis([1, 2, 3], 0.4), [0.1, 0.0, -0.02])
    write_json(obj.path / "alignment.json", Alignment({"seq_000": T}).to_json())
    np.testing.assert_allclose(read_alignment(obj).T_obj_plate["seq_000"], T)
    write_json(
        obj.path / "alignment.json", {"sequences": {"seq_000": {"T_obj_plate": np.eye(3).tolist()}}}
    )
    with pytest.raises(StorageError, match="seq_000"):
        read_alignment(obj)
    write_json(obj.path / "alignment.json", {"seqs": {}})
    with pytest.raises(StorageError, match="sequences"):
        read_alignment(obj)


# ---------------------------------------------------------------- simulated rig

OBJECT = "epsom_salts"


# The mesh's true pose in each sequence's plate frame, where the simulator's stage put it.
TRUE_T_PLATE_OBJ: dict[int, np.ndarray] = {}


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> tuple[ObjectDir, np.ndarray]:
    """Two sequences of 8 views at 320x240 on the mock rig, captured with the true T_cam_table."""
    obj, T, world = capture_small(tmp_path_factory.mktemp("clouds"), OBJECT, 2, seed=4)
    for s in range(2):  # placing is seeded: the pose capture's stage used
        TRUE_T_PLATE_OBJ[s] = world.T_axis_plate @ world.place_object(s)
    return obj, T


def true_T_plate_obj(seq: SequenceDir) -> np.ndarray:
    """The mesh's pose in the sequence's plate frame (the simulator's placement: the stage's
    resting pose on the plate's wobbling top, not derived from the pose formula)."""
    return TRUE_T_PLATE_OBJ[seq.index]


def distances_to_mesh(points: np.ndarray, T_frame_mesh: np.ndarray) -> np.ndarray:
    return surface_distances(points, demo_mesh(OBJECT), T_frame_mesh)


def mesh_normals_at(points: np.ndarray, T_frame_mesh: np.ndarray) -> np.ndarray:
    """(N, 3) outward normals of the true mesh's nearest triangles."""
    scene = mesh_scene(demo_mesh(OBJECT), T_frame_mesh)
    cp = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    return cp["primitive_normals"].numpy()


def test_sequence_cloud_lies_on_the_true_surface(captured: tuple[ObjectDir, np.ndarray]) -> None:
    obj, T = captured
    seq = obj.sequence(0)
    calls: list[tuple[int, int]] = []
    cloud = sequence_cloud(seq, progress=lambda i, n: calls.append((i, n)))
    assert calls[-1] == (8, 8)
    p = np.asarray(cloud.points)
    assert len(p) > 2000 and cloud.has_normals() and cloud.has_colors()
    d = distances_to_mesh(p, true_T_plate_obj(seq))
    assert np.median(d) < 0.002
    assert np.percentile(d, 90) < 0.004
    assert p[:, 2].min() >= CloudConfig().min_height_m - 1e-9  # no plate points
    # Normals point out of the object, like the true surface's (edges may disagree).
    dots = np.sum(np.asarray(cloud.normals) * mesh_normals_at(p, true_T_plate_obj(seq)), axis=1)
    assert np.mean(dots > 0.5) > 0.85
    # The object's label colours are kept (not all grey).
    assert np.ptp(np.asarray(cloud.colors), axis=0).max() > 0.3

    # A table axis 3 degrees off smears the views apart: the check above can fail.
    bad = T @ make_T(rot_axis([1, 0, 0], np.deg2rad(3.0)), [0.0, 0.0, 0.0])
    d_bad = distances_to_mesh(np.asarray(sequence_cloud(seq, bad).points), true_T_plate_obj(seq))
    assert np.median(d_bad) > 2 * np.median(d)


def test_write_sequence_cloud_and_errors(
    captured: tuple[ObjectDir, np.ndarray], tmp_path: Path
) -> None:
    obj, _ = captured
    seq = obj.sequence(1)
    path = write_sequence_cloud(seq)
    assert path == seq.path / "cloud.ply"
    assert b"property float x" in path.read_bytes()[:300]
    back = read_cloud(path)
    d = distances_to_mesh(np.asarray(back.points), true_T_plate_obj(seq))
    assert np.median(d) < 0.002

    # A sequence captured before calibration needs T_cam_table from the caller.
    rec = json.loads((seq.path / "sequence.json").read_text())
    uncal = tmp_path / "seq_000"
    uncal.mkdir()
    write_json(uncal / "sequence.json", {**rec, "T_cam_table": None})
    with pytest.raises(EnrollError, match="calibrat"):
        sequence_cloud(SequenceDir(uncal))
    # Empty masks: no points, a clear error.
    for sub in ("color", "depth"):
        (uncal / sub).symlink_to(seq.path / sub)
    (uncal / "mask").mkdir()
    for v in rec["views"]:
        o3d.io.write_image(
            str(uncal / v["mask"]), o3d.geometry.Image(np.zeros((240, 320), np.uint8))
        )
    with pytest.raises(EnrollError, match="no object points"):
        sequence_cloud(SequenceDir(uncal), np.array(rec["T_cam_table"]))


def test_model_cloud_with_true_alignment_lies_on_the_mesh(
    captured: tuple[ObjectDir, np.ndarray],
) -> None:
    obj, _ = captured
    # The object frame is the mesh frame: T_obj_plate = inv(T_plate_obj).
    align = Alignment({s.path.name: inv_T(true_T_plate_obj(s)) for s in obj.sequences()})
    assert len(align.T_obj_plate) == 2
    write_json(obj.path / "alignment.json", align.to_json())
    path = write_model_cloud(obj)
    assert path == obj.path / "model.ply"
    model = read_cloud(path)
    p = np.asarray(model.points)
    d = distances_to_mesh(p, np.eye(4))
    assert np.median(d) < 0.002
    # Two resting poses see more of the object than one.
    one = model_cloud(obj, Alignment({"seq_000": align.T_obj_plate["seq_000"]}))
    assert len(p) > 1.1 * len(one.points)
    # Points really are in the object frame: the mesh's bounds hold them (with a little slack).
    mesh = demo_mesh(OBJECT)
    lo, hi = mesh.bounds
    assert np.all(p > lo - 0.005) and np.all(p < hi + 0.005)
    with pytest.raises(EnrollError, match="aligned"):
        model_cloud(obj, Alignment({"seq_009": np.eye(4)}))


def test_sequence_cloud_points_transform_like_the_pose_formula(
    captured: tuple[ObjectDir, np.ndarray],
) -> None:
    """Moving the plate-frame cloud into a view's camera frame reproduces that view's depth."""
    obj, T = captured
    seq = obj.sequence(0)
    rec = seq.record()
    view = rec.views[3]
    cloud = np.asarray(sequence_cloud(seq).points)
    p_cam = transform_points(T_cam_plate(T, view.angle_rad), cloud)
    K = rec.camera.intrinsics.K
    uvw = p_cam @ K.T
    uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
    depth = seq.load_depth(view).astype(np.float64) * rec.camera.depth_scale
    mask = seq.load_mask(view)
    h, w = depth.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv, z = uv[inside], p_cam[inside, 2]
    d = depth[uv[:, 1], uv[:, 0]]
    seen = mask[uv[:, 1], uv[:, 0]] & (d > 0) & (np.abs(d - z) < 0.01)  # front surface
    assert seen.sum() > 500
    assert np.median(np.abs(d[seen] - z[seen])) < 0.002
