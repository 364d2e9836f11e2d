"""The turntable fit: camera-to-table pose from board views at measured plate angles. Pure math.

Model. View i shows the board frame B at measured angle θ_i:

    T_cam_B(θ_i) = T_cam_table · Rz(θ_i) · T_table_B,    T_table_B = [R_tilt | (bx, by, 0)]

T_cam_table has 6 free parameters. T_table_B has 4: the board's in-plane offset (bx, by) (the
board needn't be centred on the plate) and a small tilt R_tilt (rotation vector (αx, αy, 0): a
board not lying quite flat must not tilt the axis). Its yaw and height are the gauge, fixed at 0:

- table +z is the rotation axis, pointing up (to the board's printed face) and such that the
  plate turns counter-clockwise about it as the measured angle grows;
- the table origin is the point of the axis in the board's plane (the plate's top surface for
  a paper-thin board; `CalibConfig.board_thickness_m` lowers it for a thicker one);
- table +x is the board's x axis (its printed image's columns) at measured angle 0, projected
  onto the plate. So an encoder offset and a board laid askew are the same thing: both turn x.

`fit_turntable` initialises in closed form (axis = the common fixed direction of the relative
board rotations; rotation = chordal mean of R_i · Rz(-θ_i); origin and offset by linear least
squares on the board positions) and then minimises the reprojection error of every corner in
every view jointly over all 10 parameters (scipy least_squares, soft-L1 loss of 1 px scale).
`encoder_check` then frees each view's angle to measure the encoder's offset, scale and backlash.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from enroll.geometry import inv_T, make_T, rot_z, rotation_angle

#: the board's normal and the fitted axis may disagree by this much before we call it reversed.
_MAX_AXIS_BOARD_ANGLE = np.deg2rad(60.0)


class FitError(ValueError):
    """The views cannot determine the axis (too few, angles too close, axis reversed).

    `calibrate` turns it into a user-facing CalibrationError.
    """


@dataclass(frozen=True)
class BoardView:
    """One view's input to the fit.

    image_points: (N, 2) detected corners, pixels. object_points: (N, 3) those corners in the
    board frame B. T_cam_board: (4, 4) the view's own PnP pose (for the initialisation).
    angle_rad: the measured plate angle. direction: +1 when the plate reached this stop turning
    counter-clockwise (angle increasing), -1 when turning back (for the backlash estimate).
    """

    image_points: np.ndarray
    object_points: np.ndarray
    T_cam_board: np.ndarray
    angle_rad: float
    direction: int = 1


@dataclass(frozen=True)
class EncoderCheck:
    """The board's own rotation against the encoder.

    With φ_i the angle that best explains view i's corners (table and board held at the fit):
    φ_i - θ_i ≈ offset_rad + (scale - 1) · θ_i - direction_i · backlash_rad / 2.
    offset_rad is relative to the table x axis (≈ 0 by construction when no backlash views);
    backlash_rad is None when every stop was approached from the same side. residual_rms_rad
    / residual_max_rad: what the linear model leaves (jitter of the encoder or plate).
    """

    offset_rad: float
    scale: float
    backlash_rad: float | None
    residual_rms_rad: float
    residual_max_rad: float
    angle_error_rad: tuple[float, ...]  # φ_i - θ_i per view

    def to_json(self) -> dict[str, object]:
        return {
            "offset_rad": self.offset_rad,
            "scale": self.scale,
            "backlash_rad": self.backlash_rad,
            "residual_rms_rad": self.residual_rms_rad,
            "residual_max_rad": self.residual_max_rad,
            "angle_error_rad": list(self.angle_error_rad),
        }


@dataclass(frozen=True)
class TurntableFit:
    """The result of `fit_turntable`.

    T_cam_table, T_table_board: (4, 4). reprojection_rms_px: over all corners of all views;
    view_rms_px: (n_views,) per view. view_rot_err_deg / view_trans_err_mm: (n_views,) how far
    each view's own PnP pose is from the fitted model (the "axis residual": large values mean the
    board moved on the plate or the plate wobbles). board_tilt_deg: the board's plane against
    the plate's (a board not lying flat).
    """

    T_cam_table: np.ndarray
    T_table_board: np.ndarray
    reprojection_rms_px: float
    view_rms_px: np.ndarray
    view_rot_err_deg: np.ndarray
    view_trans_err_mm: np.ndarray
    board_tilt_deg: float
    n_corners: int
    encoder: EncoderCheck


# ---------------------------------------------------------------- helpers


def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of (n, 3, 3) rotations: the SO(3) matrix nearest to their sum."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest (3, 3) rotation taking unit vector a to unit vector b (a != -b)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


def fixed_axis(Rs: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Unit axis a (camera frame) about which (n, 3, 3) rotations R_i = Q(θ_i) · R_0 turn.

    a spans the common null space of (R_i R_0^T - I) (least squares, via SVD); its sign makes
    the rotation counter-clockwise about a as θ grows.
    """
    Q = Rs @ Rs[0].T
    A = (Q - np.eye(3)).reshape(-1, 3)
    a = np.linalg.svd(A)[2][-1]
    rv = Rotation.from_matrix(Q).as_rotvec() @ a
    dtheta = np.asarray(angles) - angles[0]
    vote = np.sum(np.sin(rv) * np.sin(dtheta))
    return a if vote >= 0 else -a


def _project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    uvw = p_cam @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def _T_table_board(p: np.ndarray) -> np.ndarray:
    """T_table_B from (αx, αy, bx, by)."""
    return make_T(Rotation.from_rotvec([p[0], p[1], 0.0]).as_matrix(), [p[2], p[3], 0.0])


# ---------------------------------------------------------------- fit


def initial_guess(views: list[BoardView]) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form (T_cam_table, T_table_board) from the per-view PnP poses (no tilt)."""
    Rs = np.stack([v.T_cam_board[:3, :3] for v in views])
    ts = np.stack([v.T_cam_board[:3, 3] for v in views])
    th = np.array([v.angle_rad for v in views])
    a = fixed_axis(Rs, th)
    if np.arccos(np.clip(a @ Rs[:, :, 2].mean(0) / np.linalg.norm(Rs[:, :, 2].mean(0)), -1, 1)) > (
        _MAX_AXIS_BOARD_ANGLE
    ):
        raise FitError(
            "the plate turns clockwise seen from above as the measured angle grows "
            "(or the board lies upside down): the turntable's direction is reversed"
        )
    R0 = mean_rotation(np.stack([R @ rot_z(-t) for R, t in zip(Rs, th)]))
    R_cam_table = rotation_aligning(R0[:, 2], a) @ R0
    # t_i = c + R_cam_table Rz(θ_i) (bx, by, 0): linear in (c, bx, by).
    A = np.zeros((3 * len(views), 5))
    for i, t in enumerate(th):
        A[3 * i : 3 * i + 3, :3] = np.eye(3)
        A[3 * i : 3 * i + 3, 3:] = (R_cam_table @ rot_z(t))[:, :2]
    x = np.linalg.lstsq(A, ts.reshape(-1), rcond=None)[0]
    return make_T(R_cam_table, x[:3]), make_T(np.eye(3), [x[3], x[4], 0.0])


def fit_turntable(
    views: list[BoardView],
    K: np.ndarray,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    loss_scale_px: float = 1.0,
) -> TurntableFit:
    """Jointly fit T_cam_table and the board's placement to all views (see the module doc).

    views: at least 3, with angles spread over more than ~30 degrees (FitError otherwise).
    K: (3, 3) camera matrix. init: optional (T_cam_table, T_table_board) to start from.
    """
    if len(views) < 3:
        raise FitError(f"need at least 3 board views, have {len(views)}")
    th = np.array([v.angle_rad for v in views])
    spread = np.ptp(np.unwrap(np.sort(np.mod(th, 2 * np.pi))))
    if spread < np.deg2rad(30.0):
        raise FitError(f"the views span only {np.rad2deg(spread):.1f} deg of plate angle")
    T0, B0 = init if init is not None else initial_guess(views)
    R0 = T0[:3, :3]
    obj = [v.object_points for v in views]
    img = [v.image_points for v in views]
    Rz = [rot_z(t) for t in th]
    tilt0 = Rotation.from_matrix(B0[:3, :3]).as_rotvec()

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The rotation is a correction on the initial one: no singularity near the solution.
        T = make_T(R0 @ Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6])
        return T, _T_table_board(x[6:10])

    def residuals(x: np.ndarray) -> np.ndarray:
        T, B = unpack(x)
        out = []
        for o, u, rz in zip(obj, img, Rz):
            R = T[:3, :3] @ rz @ B[:3, :3]
            t = T[:3, :3] @ rz @ B[:3, 3] + T[:3, 3]
            out.append((_project(K, o @ R.T + t) - u).ravel())
        return np.concatenate(out)

    x0 = np.concatenate([np.zeros(3), T0[:3, 3], tilt0[:2], B0[:2, 3]])
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=loss_scale_px, x_scale="jac")
    T, B = unpack(sol.x)
    r = residuals(sol.x).reshape(-1, 2)
    counts = [len(o) for o in obj]
    splits = np.cumsum(counts)[:-1]
    per_view = [np.sqrt(np.mean(np.sum(rv**2, axis=1))) for rv in np.split(r, splits)]
    rot_err, trans_err = [], []
    for v, rz in zip(views, Rz):
        model = T @ make_T(rz, np.zeros(3)) @ B
        d = inv_T(model) @ v.T_cam_board
        rot_err.append(np.rad2deg(rotation_angle(d[:3, :3])))
        trans_err.append(1000.0 * np.linalg.norm(v.T_cam_board[:3, 3] - model[:3, 3]))
    enc = encoder_check(views, K, T, B)
    return TurntableFit(
        T_cam_table=T,
        T_table_board=B,
        reprojection_rms_px=float(np.sqrt(np.mean(np.sum(r**2, axis=1)))),
        view_rms_px=np.array(per_view),
        view_rot_err_deg=np.array(rot_err),
        view_trans_err_mm=np.array(trans_err),
        board_tilt_deg=float(np.rad2deg(rotation_angle(B[:3, :3]))),
        n_corners=int(sum(counts)),
        encoder=enc,
    )


def encoder_check(
    views: list[BoardView], K: np.ndarray, T_cam_table: np.ndarray, T_table_board: np.ndarray
) -> EncoderCheck:
    """Free each view's plate angle (table and board fixed), compare with the encoder."""
    th = np.array([v.angle_rad for v in views])
    phis = []
    for v, t in zip(views, th):

        def res(x: np.ndarray, v: BoardView = v) -> np.ndarray:
            M = T_cam_table @ make_T(rot_z(float(x[0])), np.zeros(3)) @ T_table_board
            return (_project(K, v.object_points @ M[:3, :3].T + M[:3, 3]) - v.image_points).ravel()

        phis.append(least_squares(res, [t], loss="soft_l1", f_scale=1.0).x[0])
    d = np.array(phis) - th
    dirs = np.array([v.direction for v in views], dtype=np.float64)
    both = bool(np.any(dirs > 0) and np.any(dirs < 0))
    cols = [np.ones_like(th), th] + ([-dirs / 2.0] if both else [])
    A = np.stack(cols, axis=1)
    coef = np.linalg.lstsq(A, d, rcond=None)[0]
    resid = d - A @ coef
    return EncoderCheck(
        offset_rad=float(coef[0]),
        scale=float(1.0 + coef[1]),
        backlash_rad=float(coef[2]) if both else None,
        residual_rms_rad=float(np.sqrt(np.mean(resid**2))),
        residual_max_rad=float(np.max(np.abs(resid))),
        angle_error_rad=tuple(float(x) for x in d),
    )
