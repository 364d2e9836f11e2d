"""The simulated rig's ground truth for alignment, and errors against it (tests, benchmarks).

The true T_obj_plate of sequence s, in the mesh frame, from its gt/poses.json and the measured
angle the cloud was built with: T_obj_plate = inv(T_cam_obj_true[view 0]) · T_cam_table ·
Rz(θ_0). The bar judges relative poses (a sequence against the reference), modulo symmetry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from enroll.dataset import SequenceDir
from enroll.errors import EnrollError
from enroll.geometry import T_cam_plate, inv_T, make_T, rotation_angle
from enroll.symmetry import SymmetrySpec


def true_T_obj_plate(seq: SequenceDir) -> np.ndarray:
    """(4, 4) the sequence's plate frame in the mesh frame, from the simulator's truth."""
    gt = seq.load_ground_truth()
    if gt is None:
        raise EnrollError(f"{seq.path} has no gt/poses.json (not a simulated capture)")
    rec = seq.record()
    T_cam_table = rec.T_cam_table_array
    if T_cam_table is None:
        raise EnrollError(f"{seq.path} has no T_cam_table")
    T_cam_obj0 = np.asarray(gt["views"][0]["T_cam_obj"], np.float64)
    return inv_T(T_cam_obj0) @ T_cam_plate(T_cam_table, rec.views[0].angle_rad)


@dataclass(frozen=True)
class PoseError:
    rot_deg: float
    trans_mm: float


def relative_error(
    T_ref_s_est: np.ndarray,
    T_obj_plate_true_ref: np.ndarray,
    T_obj_plate_true_s: np.ndarray,
    symmetry: SymmetrySpec,
    center_obj: np.ndarray,
) -> PoseError:
    """Error of an estimated T_ref_s (sequence s's plate frame in the reference's), modulo the
    object's symmetry (in the mesh frame, about axes through its origin).

    The estimate puts s's plate at T_true_ref · T_ref_s in the mesh frame; D = that · inv(true)
    must be a symmetry element G. Rotation error: min over G of angle(G⁻¹ D). Translation error:
    how far D moves `center_obj` (3,) (mesh frame) from where G takes it.
    """
    D = T_obj_plate_true_ref @ T_ref_s_est @ inv_T(T_obj_plate_true_s)
    G = symmetry.nearest(D[:3, :3])
    c = np.asarray(center_obj, np.float64)
    moved = D[:3, :3] @ c + D[:3, 3]
    return PoseError(
        float(np.degrees(rotation_angle(G.T @ D[:3, :3]))),
        float(np.linalg.norm(moved - G @ c) * 1e3),
    )


__all__ = ["PoseError", "relative_error", "true_T_obj_plate", "make_T"]
