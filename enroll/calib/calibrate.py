"""`enroll calibrate`: turn the board through the plate's circle, detect it, fit the table.

The plate stops at `n_angles` angles evenly spread over one turn (approached turning
counter-clockwise), then turns back through `n_return` of them (approached clockwise) so that the
encoder check can measure backlash.

Depth is not part of the fit: reprojection over ~300 corners already places the board to a few
tenths of a millimetre, while a real sensor's depth can be biased by millimetres against its
colour image. Depth is *checked* instead (`depth_check`, rig.json "depth_check"), because the
clouds are built from depth placed with this colour-derived T_cam_table.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from enroll.calib.board import BoardSpec, board_image
from enroll.calib.detect import BoardDetector
from enroll.calib.fit import BoardView, FitError, TurntableFit, fit_turntable
from enroll.calib.rigfile import (
    AxisResiduals,
    CalibrationError,
    CameraIdentity,
    DepthCheck,
    RigCalibration,
)
from enroll.capture.settle import SettleConfig, settled_frame
from enroll.dataset import matrix_rows
from enroll.devices.base import Intrinsics, RGBDFrame, Rig
from enroll.geometry import make_T, rot_z

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class CalibConfig:
    """How to calibrate, and what counts as a good enough fit.

    board: the ChArUco board (print it with `write_board_image`). board_px_per_m: resolution
    of the board image handed to `Stage.place_board` (a simulated stage renders it; a person
    ignores it). n_angles: stops over one turn (>= min_views). n_return: stops revisited
    turning back (0 = no backlash estimate). min_views: fewer detected views is an error.
    max_rms_px: a joint fit worse than this is an error (the board moved or is not flat).
    timeout_s: per turn. settle: how the frame of each stop is read (past the frames queued
    before the move, blurred by it or by auto exposure catching up; enroll.capture.settle).
    board_thickness_m: how far the board's printed face stands above the plate (paper ~0.1 mm,
    foam board 3-5 mm): the table origin is lowered by it onto the plate's surface.
    The warn_* limits flag a usable calibration with a problem worth fixing.
    """

    board: BoardSpec = field(default_factory=BoardSpec)
    board_px_per_m: float = 3000.0
    board_thickness_m: float = 0.0
    n_angles: int = 16
    n_return: int = 4
    min_views: int = 12
    min_corners: int = 8
    max_rms_px: float = 1.5
    timeout_s: float = 10.0
    settle: SettleConfig = field(default_factory=SettleConfig)
    warn_tilt_deg: float = 2.0
    warn_trans_mm: float = 2.0
    warn_encoder_deg: float = 0.25
    warn_scale: float = 0.005
    warn_backlash_deg: float = 0.5
    warn_depth_mm: float = 2.0

    def __post_init__(self) -> None:
        if self.min_views < 3:
            raise CalibrationError("min_views must be at least 3")
        if self.n_angles < self.min_views:
            # Caught here, not after the turn, as "board found in only n views"; and before
            # the checks of parameters the user never gives (n_return), which --angles decides.
            raise CalibrationError(
                f"--angles {self.n_angles} is too few: the fit needs the board in at least "
                f"{self.min_views} views, so use --angles {self.min_views} or more"
            )
        if not 0 <= self.n_return < self.n_angles:
            raise CalibrationError("n_return must be between 0 and n_angles - 1")
        if self.board_thickness_m < 0:
            raise CalibrationError("board_thickness_m cannot be negative")


def schedule(config: CalibConfig) -> list[tuple[float, int]]:
    """(commanded angle rad, direction of approach) for every stop, in order."""
    n = config.n_angles
    step = 2 * np.pi / n
    # Half a step off zero: the first stop is then surely reached turning counter-clockwise from
    # home, whichever way home() turned.
    stops = [((k + 0.5) * step, 1) for k in range(n)]
    back = [n - 2 - 2 * j for j in range(config.n_return)]
    stops += [((k + 0.5) * step, -1) for k in back if k >= 0]
    return stops


@dataclass(frozen=True)
class CalibView:
    """One stop's input: the image, the measured angle, the direction it was approached from.

    depth_m: optional (H, W) float32 metres (NaN = none) aligned to `color`, for the depth check.
    """

    color: np.ndarray  # (H, W, 3) uint8 RGB
    angle_rad: float
    direction: int = 1
    depth_m: np.ndarray | None = None


def calibrate(
    rig: Rig, config: CalibConfig = CalibConfig(), progress: Progress | None = None
) -> RigCalibration:
    """Calibrate a connected rig: lay the board, home, turn through the stops, detect and fit.

    Raises CalibrationError when too few views show the board or the fit is poor; the result's
    `warnings` list milder problems. Writes nothing: `write_rig` does.
    """
    _, board = board_image(config.board, config.board_px_per_m)
    rig.stage.place_board(board)
    rig.turntable.home()
    stops = schedule(config)
    views: list[CalibView] = []
    intr: Intrinsics | None = None
    for i, (angle, direction) in enumerate(stops):
        measured = rig.turntable.rotate_to(angle, timeout_s=config.timeout_s)
        frame: RGBDFrame = settled_frame(rig.camera, config.settle).frame
        intr = frame.intrinsics
        views.append(CalibView(frame.color, float(measured), direction, frame.depth_m()))
        if progress is not None:
            progress(i + 1, len(stops))
    assert intr is not None
    return calibrate_views(views, intr, rig.camera.describe(), config)


#: ArUco decoding needs about this many pixels per marker cell; below it no lighting helps.
MIN_MARKER_CELL_PX = 3.0


def marker_cell_px(
    views: Sequence[CalibView], intrinsics: Intrinsics, spec: BoardSpec
) -> float | None:
    """How many pixels one marker cell spans, from the plate's depth at the image centre
    (where the board lies), or None without depth there."""
    z = []
    for v in views:
        if v.depth_m is None:
            continue
        h, w = v.depth_m.shape
        centre = v.depth_m[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3]
        if np.isfinite(centre).any():
            z.append(float(np.nanmedian(centre)))
    if not z:
        return None
    cells = spec.marker_bits + 2  # the code plus its one-cell black border on each side
    return intrinsics.fx * spec.marker_m / float(np.median(z)) / cells


def _not_found_advice(views: Sequence[CalibView], intrinsics: Intrinsics, spec: BoardSpec) -> str:
    cell = marker_cell_px(views, intrinsics, spec)
    if cell is not None and cell < MIN_MARKER_CELL_PX:
        return (
            f"at {intrinsics.width}x{intrinsics.height} a marker cell spans only {cell:.1f} px "
            f"(decoding needs about {MIN_MARKER_CELL_PX:g}): use a higher resolution, move the "
            "camera closer, or print a board with larger squares"
        )
    return (
        "light it evenly without glare, check the camera's focus, "
        "and lay the board flat and whole in view"
    )


def calibrate_views(
    views: Sequence[CalibView],
    intrinsics: Intrinsics,
    camera_describe: dict[str, str],
    config: CalibConfig = CalibConfig(),
) -> RigCalibration:
    """Detect the board in already captured views and fit (the part of `calibrate` after I/O)."""
    detector = BoardDetector(config.board, config.min_corners)
    fit_views: list[BoardView] = []
    depths: list[np.ndarray | None] = []
    for v in views:
        det = detector.detect(v.color, intrinsics)
        if det is None:
            log.info("board not found at %.1f deg", np.rad2deg(v.angle_rad))
            continue
        fit_views.append(
            BoardView(
                det.image_points, det.object_points, det.T_cam_board, v.angle_rad, v.direction
            )
        )
        depths.append(v.depth_m)
    skipped = len(views) - len(fit_views)
    if len(fit_views) < config.min_views:
        raise CalibrationError(
            f"the board was found in only {len(fit_views)} of {len(views)} views "
            f"(need {config.min_views}): " + _not_found_advice(views, intrinsics, config.board)
        )
    try:
        fit = fit_turntable(fit_views, intrinsics.K)
    except FitError as e:
        raise CalibrationError(f"calibration failed: {e}") from e
    if fit.reprojection_rms_px > config.max_rms_px:
        raise CalibrationError(
            f"calibration fit is poor: {fit.reprojection_rms_px:.2f} px RMS reprojection error "
            f"(limit {config.max_rms_px:g}); keep the board flat and still on the plate and "
            "check that the camera does not move"
        )
    # The fit puts the origin in the board's plane; the table frame's is on the plate below it.
    lower = make_T(np.eye(3), [0.0, 0.0, -config.board_thickness_m])
    T_cam_table = fit.T_cam_table @ lower
    depth = depth_check(fit, fit_views, depths)
    warnings = _warnings(fit, config, depth)
    for w in warnings:
        log.warning("calibration: %s", w)
    return RigCalibration(
        T_cam_table=matrix_rows(T_cam_table),
        reprojection_rms_px=fit.reprojection_rms_px,
        axis_residuals=AxisResiduals(
            rot_mean_deg=float(fit.view_rot_err_deg.mean()),
            rot_max_deg=float(fit.view_rot_err_deg.max()),
            trans_mean_mm=float(fit.view_trans_err_mm.mean()),
            trans_max_mm=float(fit.view_trans_err_mm.max()),
            view_rms_max_px=float(fit.view_rms_px.max()),
            board_tilt_deg=fit.board_tilt_deg,
            board_offset_m=(float(fit.T_table_board[0, 3]), float(fit.T_table_board[1, 3])),
            n_corners=fit.n_corners,
        ),
        encoder=fit.encoder,
        camera=CameraIdentity.from_camera(camera_describe, intrinsics),
        board=config.board,
        depth_check=depth,
        n_views_used=len(fit_views),
        n_views_skipped=skipped,
        warnings=tuple(warnings),
    )


def depth_check(
    fit: TurntableFit, views: Sequence[BoardView], depths: Sequence[np.ndarray | None]
) -> DepthCheck | None:
    """Measured depth at the detected corners minus the fitted board's, over all views.

    The clouds come from depth placed with a T_cam_table found from colour: a bias here (depth
    not registered to colour, a wrong depth scale) shifts every cloud by as much. None when no
    view has depth at its corners.
    """
    if len(views) != len(depths):
        raise ValueError(f"{len(views)} views but {len(depths)} depth images")
    diffs = []
    for v, d in zip(views, depths):
        if d is None:
            continue
        T = fit.T_cam_table @ make_T(rot_z(v.angle_rad), np.zeros(3)) @ fit.T_table_board
        z_model = (v.object_points @ T[:3, :3].T + T[:3, 3])[:, 2]
        uv = np.round(v.image_points).astype(int)
        h, w = d.shape
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        z = np.full(len(uv), np.nan)
        z[ok] = d[uv[ok, 1], uv[ok, 0]]
        z[z <= 0] = np.nan
        diffs.append(z - z_model)
    dz = np.concatenate(diffs) if diffs else np.zeros(0)
    dz = dz[np.isfinite(dz)]
    if len(dz) == 0:
        return None
    med = float(np.median(dz))
    return DepthCheck(
        median_mm=1000.0 * med,
        spread_mm=1000.0 * 1.4826 * float(np.median(np.abs(dz - med))),
        n=int(len(dz)),
    )


def _warnings(fit: TurntableFit, c: CalibConfig, depth: DepthCheck | None = None) -> list[str]:
    out = []
    if depth is not None and abs(depth.median_mm) > c.warn_depth_mm:
        out.append(
            f"depth disagrees with the colour image by {depth.median_mm:+.1f} mm at the board: "
            "check the depth-to-colour registration and the depth scale"
        )
    e = fit.encoder
    if fit.board_tilt_deg > c.warn_tilt_deg:
        out.append(
            f"the board is tilted {fit.board_tilt_deg:.1f} deg against the plate: lay it flat"
        )
    if fit.view_trans_err_mm.max() > c.warn_trans_mm:
        out.append(
            f"a view's board position is {fit.view_trans_err_mm.max():.1f} mm off the fitted "
            "rotation: the board may slide, or the plate wobbles"
        )
    if np.rad2deg(e.residual_max_rad) > c.warn_encoder_deg:
        out.append(
            f"the plate's angle differs from the encoder's by up to "
            f"{np.rad2deg(e.residual_max_rad):.2f} deg: check the turntable's coupling"
        )
    if abs(e.scale - 1.0) > c.warn_scale:
        out.append(f"the encoder's angle scale is {e.scale:.4f} (expected 1): check its resolution")
    if e.backlash_rad is not None and abs(np.rad2deg(e.backlash_rad)) > c.warn_backlash_deg:
        out.append(
            f"the turntable has {np.rad2deg(e.backlash_rad):.2f} deg of backlash: "
            "approach every stop from the same side"
        )
    return out
