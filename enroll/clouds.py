"""Per-sequence point clouds in the plate frame, and the object's model cloud. open3d.

A sequence cloud: every view's masked depth back-projected (camera frame), moved into the plate
frame with `inv(T_cam_plate(T_cam_table, θ_i))` (θ_i the measured angle), then fused: voxel grid
(which averages position, colour and normal per voxel), statistical outlier removal. Normals are
estimated per view and turned towards that view's camera, so they point out of the surface.
Written to `seq_NNN/cloud.ply`: binary PLY, float32 x y z nx ny nz (metres, plate frame), uchar
red green blue.

The model cloud: the sequence clouds moved into the object frame with each sequence's
`T_obj_plate` from `<object>/alignment.json`, fused the same way, written to `<object>/model.ply`
(same format, object frame).

alignment.json (written by the alignment step; only these fields are read here):

    {"sequences": {"seq_000": {"T_obj_plate": 4x4 list}, "seq_001": {...}, ...}}

T_obj_plate places the sequence's plate frame in the object frame (p_obj = T_obj_plate p_plate),
so that T_cam_obj = T_cam_table · Rz(θ) · inv(T_obj_plate) (`enroll.geometry.T_cam_obj`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from enroll.capture.volume import WORK_HEIGHT_M, WORK_RADIUS_M
from enroll.dataset import ObjectDir, SequenceDir, ViewRecord, read_json
from enroll.devices.base import Intrinsics
from enroll.errors import EnrollError, StorageError
from enroll.fileio import atomic_path, remove_stale_temps, writer_lock
from enroll.geometry import T_cam_plate, inv_T, is_rigid, transform_points

log = logging.getLogger(__name__)

CLOUD_FILE = "cloud.ply"
MODEL_FILE = "model.ply"
ALIGNMENT_FILE = "alignment.json"

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class CloudConfig:
    """How views become a cloud.

    voxel_m: fusion grid (and output spacing). mask_erode_px: pixels taken off the mask's rim,
    where depth mixes object and background. max_depth_jump_m: pixels whose depth differs from a
    neighbour's (3x3) by more than this are dropped (flying pixels at depth edges).
    min_height_m: points lower than this above the plate are the plate itself.
    max_radius_m / max_height_m: the volume above the plate that can hold the object (None: no
    limit). Outlier removal drops points whose mean distance to `outlier_neighbors` neighbours
    is more than `outlier_std` standard deviations above the average. normal_radius_m /
    normal_max_nn: normal estimation.
    """

    voxel_m: float = 0.002
    mask_erode_px: int = 2
    max_depth_jump_m: float = 0.01
    min_depth_m: float = 0.1
    max_depth_m: float = 2.0
    min_height_m: float = 0.003
    max_height_m: float | None = WORK_HEIGHT_M
    max_radius_m: float | None = WORK_RADIUS_M
    outlier_neighbors: int = 20
    outlier_std: float = 2.0
    normal_radius_m: float = 0.008
    normal_max_nn: int = 30


# ---------------------------------------------------------------- one view


def backproject(
    depth_m: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the `valid` pixels: ((N, 3) float64 metres, (N, 2) int (v, u))."""
    v, u = np.nonzero(valid)
    z = depth_m[v, u].astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), np.stack([v, u], axis=1)


def valid_pixels(depth_m: np.ndarray, mask: np.ndarray, config: CloudConfig) -> np.ndarray:
    """(H, W) bool: masked pixels with trustworthy depth. depth_m: (H, W) float, NaN/0 = none."""
    d = np.nan_to_num(depth_m.astype(np.float32), nan=0.0)
    has = d > 0
    m = mask & has & (d >= config.min_depth_m) & (d <= config.max_depth_m)
    if config.mask_erode_px > 0:
        k = np.ones((2 * config.mask_erode_px + 1,) * 2, np.uint8)
        m &= cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    if config.max_depth_jump_m > 0:
        k3 = np.ones((3, 3), np.uint8)
        # Missing neighbours say nothing either way (the mask's erosion already trims the rim).
        hi = cv2.dilate(d, k3)
        lo = cv2.erode(np.where(has, d, np.float32(np.inf)), k3)
        m &= np.maximum(hi - d, d - lo) <= config.max_depth_jump_m
    return m


def view_cloud(
    color: np.ndarray,
    depth_m: np.ndarray,
    mask: np.ndarray,
    intrinsics: Intrinsics,
    T_plate_cam: np.ndarray,
    config: CloudConfig = CloudConfig(),
) -> o3d.geometry.PointCloud:
    """One view's masked surface in the plate frame, with colours and outward normals.

    color: (H, W, 3) uint8 RGB. depth_m: (H, W) metres (NaN or 0 = none). mask: (H, W) bool.
    T_plate_cam: (4, 4) the camera in the plate frame for this view.
    """
    valid = valid_pixels(depth_m, mask, config)
    p_cam, vu = backproject(depth_m, valid, intrinsics)
    p = transform_points(T_plate_cam, p_cam)
    keep = p[:, 2] >= config.min_height_m
    if config.max_height_m is not None:
        keep &= p[:, 2] <= config.max_height_m
    if config.max_radius_m is not None:
        keep &= np.hypot(p[:, 0], p[:, 1]) <= config.max_radius_m
    p, vu = p[keep], vu[keep]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.colors = o3d.utility.Vector3dVector(color[vu[:, 0], vu[:, 1]].astype(np.float64) / 255.0)
    # Thinning to the fusion grid first makes normal estimation ~6x cheaper at 640x480, and
    # fusion averages per voxel anyway.
    pcd = pcd.voxel_down_sample(config.voxel_m)
    if len(pcd.points) >= 3:
        pcd.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(config.normal_radius_m, config.normal_max_nn)
        )
        pcd.orient_normals_towards_camera_location(T_plate_cam[:3, 3])
    elif len(pcd.points):
        # Too few to fit a plane (a dark face gives a stray pixel or two), but every view
        # must carry normals: open3d's `+=` drops all of a cloud's normals when it adds one
        # without, and the fused cloud of a domino standing on edge had lost them all.
        to_cam = T_plate_cam[:3, 3] - np.asarray(pcd.points)
        pcd.normals = o3d.utility.Vector3dVector(
            to_cam / np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        )
    return pcd


def fuse(clouds: list[o3d.geometry.PointCloud], config: CloudConfig) -> o3d.geometry.PointCloud:
    """Voxel-grid merge (averaging points, colours, normals per voxel) and outlier removal."""
    merged = o3d.geometry.PointCloud()
    for c in clouds:
        merged += c
    if merged.is_empty():
        return merged
    fused = merged.voxel_down_sample(config.voxel_m)
    if len(fused.points) > config.outlier_neighbors:
        fused, _ = fused.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std)
    if fused.has_normals():
        fused.normalize_normals()
    return fused


# ---------------------------------------------------------------- a sequence


def sequence_cloud(
    seq: SequenceDir,
    T_cam_table: np.ndarray | None = None,
    config: CloudConfig = CloudConfig(),
    progress: Progress | None = None,
) -> o3d.geometry.PointCloud:
    """The fused cloud of one sequence in its plate frame (see the module doc).

    T_cam_table: (4, 4) to use instead of the one in sequence.json (needed when the sequence
    was captured before calibration). Raises EnrollError when there is none, or when no view
    yields a point (masks empty or depth missing).
    """
    rec = seq.record()
    T = rec.T_cam_table_array if T_cam_table is None else np.asarray(T_cam_table, np.float64)
    if T is None:
        raise EnrollError(
            f"{seq.path} has no T_cam_table (captured before calibration): "
            "run `enroll calibrate` and pass its rig.json's T_cam_table"
        )
    if not is_rigid(T, atol=1e-5):
        raise EnrollError(f"T_cam_table for {seq.path} is not a rigid transform")
    intr = rec.camera.intrinsics
    clouds = []
    for i, view in enumerate(rec.views):
        clouds.append(_view_from_disk(seq, view, intr, rec.camera.depth_scale, T, config))
        if progress is not None:
            progress(i + 1, len(rec.views))
    fused = fuse(clouds, config)
    if fused.is_empty():
        raise EnrollError(
            f"no object points in {seq.path}: the masks are empty or the object has no depth"
        )
    log.info("%s: %d points from %d views", seq.path.name, len(fused.points), len(rec.views))
    return fused


def _view_from_disk(
    seq: SequenceDir,
    view: ViewRecord,
    intr: Intrinsics,
    depth_scale: float,
    T_cam_table: np.ndarray,
    config: CloudConfig,
) -> o3d.geometry.PointCloud:
    depth = seq.load_depth(view)
    depth_m = depth.astype(np.float32) * np.float32(depth_scale)
    T_plate_cam = inv_T(T_cam_plate(T_cam_table, view.angle_rad))
    return view_cloud(seq.load_color(view), depth_m, seq.load_mask(view), intr, T_plate_cam, config)


def ply_bytes(cloud: o3d.geometry.PointCloud) -> bytes:
    """The whole binary little-endian PLY of `cloud`: float32 x y z (and nx ny nz when it has
    normals), uchar red green blue (when it has colours), one vertex element, no faces."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.has_normals():
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cloud.has_colors():
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(cloud.points), dtype=fields)
    for i, name in enumerate("xyz"):
        rows[name] = np.asarray(cloud.points)[:, i]
    if cloud.has_normals():
        for i, name in enumerate(("nx", "ny", "nz")):
            rows[name] = np.asarray(cloud.normals)[:, i]
    if cloud.has_colors():
        rgb = np.clip(np.round(np.asarray(cloud.colors) * 255.0), 0, 255).astype(np.uint8)
        for i, name in enumerate(("red", "green", "blue")):
            rows[name] = rgb[:, i]
    kind = {"<f4": "float", "u1": "uchar"}
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment Created by enroll\n"
        f"element vertex {len(rows)}\n"
        + "".join(f"property {kind[t]} {name}\n" for name, t in fields)
        + "end_header\n"
    )
    return header.encode("ascii") + rows.tobytes()


def write_cloud(path: Path, cloud: o3d.geometry.PointCloud) -> Path:
    """Binary PLY (`ply_bytes`), whole or not at all: written to a temporary file, checked
    (its size, then its point count as open3d reads it back) and only then renamed over `path`.
    On a full disk or any other failure the old file stays and StorageError names `path`.
    (open3d's own writer reported success on a full disk, one vertex message per lost vertex,
    and its reader takes a truncated file's point count from the header.)"""
    path = Path(path)
    data = ply_bytes(cloud)
    n = len(cloud.points)

    def reads_back(tmp: Path) -> None:
        size = tmp.stat().st_size
        got = (
            len(o3d.io.read_point_cloud(str(tmp), format="ply").points) if size == len(data) else 0
        )
        if size != len(data) or got != n:
            raise StorageError(
                f"cannot write {path}: {size} of {len(data)} bytes, {got} of {n} points read back"
            )

    with atomic_path(path, check=reads_back) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return path


def read_cloud(path: Path) -> o3d.geometry.PointCloud:
    """A cloud written by `write_cloud` (float64 in memory)."""
    if not Path(path).exists():
        raise StorageError(f"missing file {path}")
    cloud = o3d.io.read_point_cloud(str(path))
    if cloud.is_empty():
        raise StorageError(f"cannot read a point cloud from {path}")
    return cloud


def write_sequence_cloud(
    seq: SequenceDir,
    T_cam_table: np.ndarray | None = None,
    config: CloudConfig = CloudConfig(),
    progress: Progress | None = None,
) -> Path:
    """Compute `sequence_cloud` and write it to `seq_NNN/cloud.ply`; returns the path."""
    return write_cloud(seq.path / CLOUD_FILE, sequence_cloud(seq, T_cam_table, config, progress))


# ---------------------------------------------------------------- the object's model


@dataclass(frozen=True)
class Alignment:
    """The part of alignment.json read here: sequence folder name -> (4, 4) T_obj_plate."""

    T_obj_plate: dict[str, np.ndarray]

    @classmethod
    def from_json(cls, d: dict[str, object]) -> Alignment:
        # enroll.align.state is the one reader of alignment.json; this keeps its poses
        from enroll.align.state import parse_alignment

        return cls(parse_alignment(d).T_obj_plate)

    def to_json(self) -> dict[str, object]:
        return {"sequences": {k: {"T_obj_plate": v.tolist()} for k, v in self.T_obj_plate.items()}}


def read_alignment(obj: ObjectDir) -> Alignment:
    """`<object>/alignment.json`, or EnrollError naming the fix when it is missing."""
    path = obj.path / ALIGNMENT_FILE
    if not path.exists():
        raise EnrollError(
            f"{obj.name} is not aligned yet ({path} missing): run `enroll align --object {obj.name}`"
        )
    return Alignment.from_json(read_json(path))


def model_cloud(
    obj: ObjectDir,
    alignment: Alignment | None = None,
    config: CloudConfig = CloudConfig(),
    T_cam_table: np.ndarray | None = None,
) -> o3d.geometry.PointCloud:
    """All aligned sequences' clouds fused in the object frame.

    Uses each sequence's cloud.ply when present, else computes it (with `T_cam_table` if given).
    alignment: default `read_alignment(obj)`. Sequences the alignment does not list are left out.
    """
    alignment = alignment if alignment is not None else read_alignment(obj)
    clouds = []
    for seq in obj.sequences():
        T = alignment.T_obj_plate.get(seq.path.name)
        if T is None:
            log.warning("%s is not in the alignment; left out of the model", seq.path.name)
            continue
        f = seq.path / CLOUD_FILE
        c = read_cloud(f) if f.exists() else sequence_cloud(seq, T_cam_table, config)
        clouds.append(c.transform(T))
    if not clouds:
        raise EnrollError(f"no sequence of {obj.name} is both complete and aligned")
    # The sequences' points lie on one surface only as well as the alignment is good; outlier
    # removal then trims what disagrees.
    return fuse(clouds, config)


def write_model_cloud(
    obj: ObjectDir,
    alignment: Alignment | None = None,
    config: CloudConfig = CloudConfig(),
    T_cam_table: np.ndarray | None = None,
) -> Path:
    """Compute `model_cloud` and write `<object>/model.ply`; returns the path."""
    return write_cloud(obj.path / MODEL_FILE, model_cloud(obj, alignment, config, T_cam_table))


@dataclass(frozen=True)
class ObjectClouds:
    sequences: tuple[Path, ...]  # the cloud.ply written for each complete sequence
    model: Path | None  # model.ply, when the object is aligned


def write_object_clouds(
    obj: ObjectDir, config: CloudConfig = CloudConfig(), progress: Progress | None = None
) -> ObjectClouds:
    """(Re)build every complete sequence's cloud.ply and, once alignment.json exists, model.ply.

    progress(done, total) counts sequences. Raises EnrollError when the object has no complete
    sequence or one lacks T_cam_table.
    """
    if not obj.path.is_dir():
        raise EnrollError(f"{obj.name} has no complete sequence under {obj.root}")
    # One writer per object folder: a capture adding sequences, or a second `enroll clouds`,
    # is refused in one line rather than racing this run's files.
    with writer_lock(obj.path, "enroll clouds"):
        seqs = obj.sequences()
        if not seqs:
            raise EnrollError(f"{obj.name} has no complete sequence under {obj.root}")
        remove_stale_temps(obj.path)
        paths = []
        for i, seq in enumerate(seqs):
            remove_stale_temps(seq.path)
            paths.append(write_sequence_cloud(seq, config=config))
            if progress is not None:
                progress(i + 1, len(seqs))
        aligned = (obj.path / ALIGNMENT_FILE).exists()
        model = write_model_cloud(obj, config=config) if aligned else None
    return ObjectClouds(tuple(paths), model)
