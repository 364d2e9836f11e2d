"""Rigid transforms, the one pose formula, rotations as quaternions. Pure numpy.

Naming: `T_a_b` is a (4, 4) homogeneous transform taking points in frame b to frame a
(p_a = T_a_b @ p_b). Frames: cam (OpenCV camera), table (turntable: origin at the plate centre on
its top surface, +z up along the axis), plate (the table frame turned by the measured angle),
obj (the object frame chosen in alignment).
"""

from __future__ import annotations

import math

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points; returns (N, 3)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def rot_z(theta: float) -> np.ndarray:
    """(3, 3) rotation by `theta` radians about +z."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: np.ndarray, theta: float) -> np.ndarray:
    """(3, 3) rotation by `theta` about the (3,) `axis` (normalised here), Rodrigues:
    R = cos θ · I + sin θ · [a]x + (1 − cos θ) · a aᵀ. A zero axis gives NaNs."""
    # plain floats: the compositor calls this per sample, where numpy's per-call cost was 35 µs
    x, y, z = np.asarray(axis, dtype=np.float64).reshape(3).tolist()
    n = math.sqrt(x * x + y * y + z * z)
    if n == 0.0:
        return np.full((3, 3), np.nan)
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(theta), math.sin(theta)
    C = 1.0 - c
    xC, yC, zC = x * C, y * C, z * C
    return np.array(
        [
            [c + x * xC, x * yC - z * s, x * zC + y * s],
            [y * xC + z * s, c + y * yC, y * zC - x * s],
            [z * xC - y * s, z * yC + x * s, c + z * zC],
        ]
    )


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) matrix [v]x with [v]x @ u = v x u."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def T_table_plate(theta: float) -> np.ndarray:
    """(4, 4) pose of the plate frame in the table frame at measured plate angle `theta`."""
    return make_T(rot_z(theta), np.zeros(3))


def T_cam_plate(T_cam_table: np.ndarray, theta: float) -> np.ndarray:
    """(4, 4) pose of the plate frame in the camera at plate angle `theta`."""
    return T_cam_table @ T_table_plate(theta)


def T_cam_obj(T_cam_table: np.ndarray, theta: float, T_obj_plate: np.ndarray) -> np.ndarray:
    """The pose formula: the object's pose in the camera for a view at measured angle `theta`.

        T_cam_obj = T_cam_table · Rz(θ) · inv(T_obj_plate)

    `T_obj_plate` (4, 4) places the sequence's plate frame in the object frame (from alignment).
    Every label enroll writes comes from this function.
    """
    return T_cam_plate(T_cam_table, theta) @ inv_T(T_obj_plate)


def rotation_angle(R: np.ndarray) -> float:
    """Angle in radians of a (3, 3) rotation, robust near 0 and π."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when T is a (4, 4) proper rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1], atol=atol):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and np.linalg.det(R) > 0)


# ---------------------------------------------------------------- quaternions
# (w, x, y, z), Hamilton convention, R(q) acting on column vectors


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion wxyz of a (3, 3) rotation (Shepperd's method), sign with w >= 0."""
    # plain floats: one label per sample, where numpy's per-call cost would be most of it
    M = np.asarray(R, np.float64).tolist()
    tr = M[0][0] + M[1][1] + M[2][2]
    i = max(range(4), key=[tr, M[0][0], M[1][1], M[2][2]].__getitem__)  # first of equals
    if i == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [w, (M[2][1] - M[1][2]) / (4 * w), (M[0][2] - M[2][0]) / (4 * w),
             (M[1][0] - M[0][1]) / (4 * w)]  # fmt: skip
    else:
        a = i - 1
        b, c = (a + 1) % 3, (a + 2) % 3
        s = math.sqrt(max(1.0 + M[a][a] - M[b][b] - M[c][c], 0.0)) * 2  # 4 |q_a|
        q = [0.0] * 4
        q[0] = (M[c][b] - M[b][c]) / s
        q[1 + a] = s / 4
        q[1 + b] = (M[b][a] + M[a][b]) / s
        q[1 + c] = (M[c][a] + M[a][c]) / s
    n = math.sqrt(sum(v * v for v in q))
    out = np.array(q) / n
    return -out if out[0] < 0 else out


def R_from_quat(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a (4,) quaternion wxyz (normalised here)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (4,) wxyz quaternions: R(a ⊗ b) = R(a) R(b)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])
