"""What the alignment step knows of each sequence: its fused cloud (plate frame) and, per view,
the camera, the mask and the depth, so that a hypothesis can be checked against what was seen.

Images are kept at a reduced size (every `stride`-th pixel): the checks ask only whether a point
falls inside the mask and whether it lies in front of the measured surface, which needs no
full resolution.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from enroll.clouds import CLOUD_FILE, read_cloud
from enroll.dataset import ObjectDir, SequenceDir, ViewRecord
from enroll.errors import EnrollError
from enroll.geometry import T_cam_plate

log = logging.getLogger(__name__)

LOAD_THREADS = 2


@dataclass(frozen=True)
class ViewData:
    """One view, reduced: K (3, 3) of the reduced image, T_cam_plate (4, 4), mask (h, w) bool,
    depth_m (h, w) float32 (0 = none)."""

    K: np.ndarray
    T_cam_plate: np.ndarray
    mask: np.ndarray
    depth_m: np.ndarray


@dataclass(frozen=True)
class SequenceData:
    """A sequence as alignment sees it: `name` (seq_NNN), the cloud in its plate frame
    (points (N, 3) float64, normals (N, 3), colors (N, 3) in [0, 1]) and its views."""

    name: str
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    views: tuple[ViewData, ...]

    def cloud(self) -> o3d.geometry.PointCloud:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pcd.normals = o3d.utility.Vector3dVector(self.normals)
        pcd.colors = o3d.utility.Vector3dVector(self.colors)
        return pcd


def load_sequence(
    seq: SequenceDir, stride: int | None = None, max_views: int | None = None
) -> SequenceData:
    """The cloud.ply and reduced views of one complete sequence. stride: keep every stride-th
    pixel (default: as many as keep the images at least 320 pixels wide).

    Raises EnrollError naming the step to run when the cloud (or its normals) or the
    calibration is missing.
    """
    f = seq.path / CLOUD_FILE
    if not f.exists():
        raise EnrollError(
            f"{seq.path.name} of {seq.path.parent.name} has no {CLOUD_FILE}: "
            f"run `enroll clouds --object {seq.path.parent.name}` (after `enroll calibrate`)"
        )
    pcd = read_cloud(f)
    if not pcd.has_normals():
        # re-estimated normals would face either way; registration needs them outward
        raise EnrollError(
            f"{f} has no normals (written before enroll kept them for every view): "
            f"run `enroll clouds --object {seq.path.parent.name}` again"
        )
    rec = seq.record()
    T = rec.T_cam_table_array
    if T is None:
        raise EnrollError(
            f"{seq.path} has no T_cam_table: run `enroll calibrate`, then capture again"
        )
    if stride is None:
        stride = max(1, rec.camera.width // 320)
    K = rec.camera.intrinsics.K.copy()
    # pixel (u, v) of the reduced image is pixel (s u, s v) of the full one
    K[:2] /= stride
    views = rec.views
    if max_views is not None and len(views) > max_views:
        pick = np.linspace(0, len(views) - 1, max_views).round().astype(int)
        views = tuple(views[i] for i in pick)
    scale = np.float32(rec.camera.depth_scale)

    def reduced(v: ViewRecord) -> ViewData:
        depth = seq.load_depth(v)[::stride, ::stride].astype(np.float32) * scale
        mask = seq.load_mask(v)[::stride, ::stride]
        return ViewData(K, T_cam_plate(T, v.angle_rad), mask, depth)

    # OpenCV decodes the PNGs without the GIL: two threads take half the time
    with ThreadPoolExecutor(max_workers=LOAD_THREADS) as pool:
        out = list(pool.map(reduced, views))
    return SequenceData(
        seq.path.name,
        np.asarray(pcd.points, np.float64),
        np.asarray(pcd.normals, np.float64),
        np.asarray(pcd.colors, np.float64)
        if pcd.has_colors()
        else np.full((len(pcd.points), 3), 0.5),
        tuple(out),
    )


def load_object(
    obj: ObjectDir, stride: int | None = None, max_views: int | None = None
) -> list[SequenceData]:
    """Every complete sequence of `obj`, in index order. At least two are needed to align:
    fewer raise EnrollError naming the capture step."""
    seqs = obj.sequences()
    if len(seqs) < 2:
        raise EnrollError(
            f"{obj.name} has {len(seqs)} complete sequence(s) under {obj.root}; aligning needs at "
            f"least two: run `enroll capture --object {obj.name} --resume`"
        )
    return [load_sequence(s, stride, max_views) for s in seqs]
