"""Calibration: board image, detection on warped images, the turntable fit, rig.json."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.calib import (
    BoardSpec,
    CalibConfig,
    CalibrationError,
    CalibView,
    RigCalibration,
    board_image,
    calibrate,
    calibrate_views,
    detect_board,
    fit_turntable,
    load_rig,
    read_rig,
    write_board_image,
    write_rig,
)
from enroll.calib.calibrate import schedule
from enroll.calib.fit import BoardView, FitError, fixed_axis, mean_rotation
from enroll.dataset import read_png
from enroll.devices.base import Board, Intrinsics, RGBDFrame, Rig
from enroll.geometry import inv_T, make_T, rot_axis, rot_z, rotation_angle

INTR = Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)
SPEC = BoardSpec()


# ---------------------------------------------------------------- synthetic scenes


def look_at_table(
    distance: float = 0.55, elevation_deg: float = 40.0, roll: float = 0.03
) -> np.ndarray:
    """T_cam_table of a camera `distance` from the plate centre, looking down at it."""
    e = np.deg2rad(elevation_deg)
    c = np.array([0.0, -distance * np.cos(e), distance * np.sin(e)])
    z = -c / np.linalg.norm(c)
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    R = rot_axis(z, roll) @ np.column_stack([x, y, z])
    return inv_T(make_T(R, c))


def render_board(
    board: Board, T_cam_board: np.ndarray, intr: Intrinsics, bg: int = 90
) -> np.ndarray:
    """RGB image of `board` (frame B: centre, x = image columns, y = image rows up) at a pose."""
    h, w = board.image.shape[:2]
    W, H = board.size_m
    s = W / w
    # Board-plane metres -> source pixel (pixel-centre convention), and camera pixel -> plane.
    A = np.array([[1 / s, 0, W / (2 * s) - 0.5], [0, -1 / s, H / (2 * s) - 0.5], [0, 0, 1]])
    M = intr.K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]])
    src = cv2.GaussianBlur(board.image, (0, 0), 0.7)
    return cv2.warpPerspective(
        src,
        A @ np.linalg.inv(M),
        (intr.width, intr.height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderValue=(bg, bg, bg),
    )


class FakeTurntable:
    """Encoder = true angle - offset (so the plate sits `offset` ahead), lagging on the way back."""

    def __init__(self, offset: float = 0.0, backlash: float = 0.0) -> None:
        self.offset, self.backlash = offset, backlash
        self.true = 0.0
        self.measured = 0.0

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def describe(self) -> dict[str, str]:
        return {"backend": "fake"}

    def home(self) -> None:
        self.rotate_to(0.0)

    def angle(self) -> float:
        return self.measured

    def rotate_to(self, angle_rad: float, timeout_s: float = 10.0) -> float:
        direction = 1.0 if angle_rad >= self.measured else -1.0
        self.measured = angle_rad
        self.true = angle_rad + self.offset - direction * self.backlash / 2
        return self.measured


class FakeStage:
    def __init__(self) -> None:
        self.board: Board | None = None

    def clear(self) -> None:
        self.board = None

    def place_object(self, sequence: int) -> None: ...
    def place_board(self, board: Board) -> None:
        self.board = board


class FakeCamera:
    """Renders the stage's board on the turntable; no depth."""

    def __init__(
        self,
        T_cam_table: np.ndarray,
        table: FakeTurntable,
        stage: FakeStage,
        board_offset: tuple[float, float] = (0.0, 0.0),
        serial: str = "F1",
    ) -> None:
        self.T_cam_table, self.table, self.stage = T_cam_table, table, stage
        self.T_table_board_at0 = make_T(np.eye(3), [*board_offset, 0.0])
        self.serial = serial

    def connect(self) -> None: ...
    def close(self) -> None: ...
    def describe(self) -> dict[str, str]:
        return {"backend": "fake", "model": "F", "serial": self.serial}

    def read(self) -> RGBDFrame:
        assert self.stage.board is not None
        T = self.T_cam_table @ make_T(rot_z(self.table.true), np.zeros(3)) @ self.T_table_board_at0
        color = render_board(self.stage.board, T, INTR)
        return RGBDFrame(color, np.zeros(color.shape[:2], np.uint16), INTR, 0.000125, 0.0)


def fake_rig(**kw: object) -> tuple[Rig, np.ndarray]:
    T = look_at_table()
    table = FakeTurntable(kw.pop("offset", 0.0), kw.pop("backlash", 0.0))  # type: ignore[arg-type]
    stage = FakeStage()
    cam = FakeCamera(T, table, stage, **kw)  # type: ignore[arg-type]
    return Rig(cam, table, stage), T


# ---------------------------------------------------------------- board


def test_board_image_has_the_spec_size_and_is_detected_face_on(tmp_path: Path) -> None:
    img, board = board_image(SPEC, px_per_m=4000)
    assert img.dtype == np.uint8 and img.shape[2] == 3
    np.testing.assert_allclose(board.size_m, SPEC.sheet_size_m, atol=0.5 / 4000 * 2)
    assert board.size_m[0] / board.size_m[1] == pytest.approx(img.shape[1] / img.shape[0])
    # The default sheet fits a 0.3 m plate.
    assert np.hypot(*board.size_m) < 0.3
    path = write_board_image(tmp_path / "board.png", SPEC, px_per_m=4000)
    np.testing.assert_array_equal(read_png(path), img)
    from PIL import Image

    assert Image.open(path).info["dpi"][0] == pytest.approx(4000 * 0.0254, abs=0.01)
    T = make_T(rot_axis([1, 0, 0], np.pi), [0.0, 0.0, 0.5])  # face-on, looking down at it
    det = detect_board(render_board(board, T, INTR), SPEC, INTR)
    assert det is not None and det.n == SPEC.n_corners


def test_object_points_are_opencv_corners_in_the_centred_y_up_frame() -> None:
    cv = np.asarray(SPEC.cv_board().getChessboardCorners(), dtype=np.float64)
    w, h = SPEC.grid_size_m
    ours = SPEC.object_points()
    np.testing.assert_allclose(ours[:, 0], cv[:, 0] - w / 2, atol=1e-6)
    np.testing.assert_allclose(ours[:, 1], h / 2 - cv[:, 1], atol=1e-6)
    assert np.all(ours[:, 2] == 0)


def test_bad_board_specs_are_refused() -> None:
    with pytest.raises(Exception, match="dictionary"):
        BoardSpec(dictionary="DICT_9X9")
    with pytest.raises(Exception, match="smaller"):
        BoardSpec(marker_m=0.04)


@pytest.mark.parametrize("elevation, yaw_deg", [(30, 0), (40, 70), (55, 200), (40, 300)])
def test_detection_recovers_the_pose_of_a_warped_board(elevation: float, yaw_deg: float) -> None:
    _, board = board_image(SPEC, px_per_m=2500)
    T = look_at_table(elevation_deg=elevation) @ make_T(
        rot_z(np.deg2rad(yaw_deg)), [0.01, -0.02, 0.0]
    )
    det = detect_board(render_board(board, T, INTR), SPEC, INTR)
    assert det is not None and det.n >= 12
    assert det.rms_px < 0.5
    assert np.rad2deg(rotation_angle(det.T_cam_board[:3, :3].T @ T[:3, :3])) < 0.5
    assert np.linalg.norm(det.T_cam_board[:3, 3] - T[:3, 3]) < 0.002


def test_no_board_no_detection() -> None:
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    assert detect_board(noise, SPEC, INTR) is None
    assert detect_board(np.full((480, 640, 3), 128, np.uint8), SPEC, INTR) is None


# ---------------------------------------------------------------- fit (pure math)


def synthetic_views(
    T_cam_table: np.ndarray,
    T_table_board: np.ndarray,
    true_angles: np.ndarray,
    measured: np.ndarray,
    noise_px: float,
    rng: np.random.Generator,
    directions: np.ndarray | None = None,
) -> list[BoardView]:
    obj = SPEC.object_points()
    K = INTR.K
    views = []
    for i, (ta, ma) in enumerate(zip(true_angles, measured)):
        T = T_cam_table @ make_T(rot_z(ta), np.zeros(3)) @ T_table_board
        p = obj @ T[:3, :3].T + T[:3, 3]
        uv = p @ K.T
        uv = uv[:, :2] / uv[:, 2:] + rng.normal(0, noise_px, (len(obj), 2))
        ok, rvec, tvec = cv2.solvePnP(obj, uv, K, None, flags=cv2.SOLVEPNP_IPPE)
        assert ok
        T_pnp = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
        d = 1 if directions is None else int(directions[i])
        views.append(BoardView(uv, obj, T_pnp, float(ma), d))
    return views


def axis_error_deg(T_est: np.ndarray, T_true: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip(T_est[:3, 2] @ T_true[:3, 2], -1.0, 1.0))))


@settings(max_examples=12, deadline=None)
@given(
    elevation=st.floats(25, 70),
    roll=st.floats(-0.3, 0.3),
    bx=st.floats(-0.03, 0.03),
    by=st.floats(-0.03, 0.03),
    tilt=st.floats(0.0, 0.02),
    seed=st.integers(0, 2**16),
)
def test_fit_recovers_axis_and_centre_from_noisy_corners(
    elevation: float, roll: float, bx: float, by: float, tilt: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    T_true = look_at_table(elevation_deg=elevation, roll=roll)
    B = make_T(rot_axis([rng.normal(), rng.normal(), 0.0], tilt), [bx, by, 0.0])
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    fit = fit_turntable(synthetic_views(T_true, B, angles, angles, 0.2, rng), INTR.K)
    # Bounds ~2x the worst of 150 random trials (0.1 deg, 0.43 mm, 0.11 deg tilt).
    assert axis_error_deg(fit.T_cam_table, T_true) < 0.2
    assert np.linalg.norm(fit.T_cam_table[:3, 3] - T_true[:3, 3]) < 0.001
    # Same x axis (no encoder offset), so the whole transform matches.
    assert np.rad2deg(rotation_angle(fit.T_cam_table[:3, :3].T @ T_true[:3, :3])) < 0.2
    np.testing.assert_allclose(fit.T_table_board[:2, 3], [bx, by], atol=0.001)
    assert fit.board_tilt_deg == pytest.approx(np.rad2deg(tilt), abs=0.25)
    assert fit.reprojection_rms_px < 0.4
    assert fit.encoder.residual_rms_rad < np.deg2rad(0.1)


def test_encoder_check_measures_scale_backlash_and_jitter() -> None:
    rng = np.random.default_rng(1)
    T_true = look_at_table()
    B = make_T(np.eye(3), [0.01, 0.0, 0.0])
    measured = np.concatenate(
        [np.linspace(0, 2 * np.pi, 16, endpoint=False), np.deg2rad([315.0, 270.0, 225.0, 180.0])]
    )
    dirs = np.array([1] * 16 + [-1] * 4)
    backlash, scale = np.deg2rad(0.6), 1.004
    true = measured * scale - dirs * backlash / 2
    fit = fit_turntable(synthetic_views(T_true, B, true, measured, 0.1, rng, dirs), INTR.K)
    assert fit.encoder.backlash_rad == pytest.approx(backlash, abs=np.deg2rad(0.05))
    assert fit.encoder.scale == pytest.approx(scale, abs=6e-4)
    assert fit.encoder.residual_rms_rad < np.deg2rad(0.03)
    # Forward-only stops cannot tell backlash.
    fwd = fit_turntable(synthetic_views(T_true, B, measured[:16], measured[:16], 0.1, rng), INTR.K)
    assert fwd.encoder.backlash_rad is None
    # Jitter of one stop shows in the residual.
    jit = measured[:16].copy()
    jit[5] += np.deg2rad(1.0)
    bad = fit_turntable(synthetic_views(T_true, B, jit, measured[:16], 0.1, rng), INTR.K)
    assert bad.encoder.residual_max_rad > np.deg2rad(0.5)


def test_fit_shrugs_off_a_few_wrong_corners() -> None:
    """A misdetected corner or two (soft-L1 loss) must not tilt the axis."""
    rng = np.random.default_rng(3)
    T_true = look_at_table()
    B = make_T(np.eye(3), [0.01, 0.01, 0.0])
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    views = synthetic_views(T_true, B, angles, angles, 0.2, rng)
    for i in (2, 7):
        pts = views[i].image_points.copy()
        pts[:2] += 25.0
        views[i] = replace(views[i], image_points=pts)
    fit = fit_turntable(views, INTR.K)
    assert axis_error_deg(fit.T_cam_table, T_true) < 0.2
    assert np.linalg.norm(fit.T_cam_table[:3, 3] - T_true[:3, 3]) < 0.001
    assert fit.view_rms_px[[2, 7]].min() > 5.0  # the bad views stand out in the report


def test_fixed_axis_and_mean_rotation() -> None:
    a = np.array([0.2, -0.5, 0.8])
    a /= np.linalg.norm(a)
    R0 = rot_axis([1, 2, 3], 0.7)
    angles = np.linspace(0, 5, 7)
    Rs = np.stack([rot_axis(a, t) @ R0 for t in angles])
    np.testing.assert_allclose(fixed_axis(Rs, angles), a, atol=1e-9)
    np.testing.assert_allclose(fixed_axis(Rs, -angles), -a, atol=1e-9)
    Rm = mean_rotation(np.stack([rot_axis(a, t) @ R0 for t in (-0.1, 0.1)]))
    np.testing.assert_allclose(Rm, R0, atol=1e-9)


def test_fit_refuses_degenerate_input() -> None:
    rng = np.random.default_rng(2)
    T_true = look_at_table()
    B = np.eye(4)
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    with pytest.raises(FitError, match="at least 3"):
        fit_turntable(synthetic_views(T_true, B, angles[:2], angles[:2], 0.1, rng), INTR.K)
    few = np.deg2rad([0.0, 5.0, 10.0, 15.0])
    with pytest.raises(FitError, match="span"):
        fit_turntable(synthetic_views(T_true, B, few, few, 0.1, rng), INTR.K)
    # The plate turning clockwise while the encoder counts up.
    with pytest.raises(FitError, match="reversed"):
        fit_turntable(synthetic_views(T_true, B, -angles, angles, 0.1, rng), INTR.K)


# ---------------------------------------------------------------- calibrate + rig.json


def test_calibrate_on_a_rendered_rig_recovers_the_table(tmp_path: Path) -> None:
    offset = np.deg2rad(1.5)
    rig, T_true = fake_rig(offset=offset, backlash=np.deg2rad(0.4), board_offset=(0.015, -0.01))
    calls: list[tuple[int, int]] = []
    with rig:
        calib = calibrate(
            rig, CalibConfig(n_angles=12, n_return=3), progress=lambda i, n: calls.append((i, n))
        )
    assert calls[-1] == (15, 15) and len(calls) == 15
    T = calib.T_cam_table_array
    assert axis_error_deg(T, T_true) < 0.2
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.001
    # The table x axis is the board's at encoder 0, which the encoder offset turned.
    yaw = np.arctan2(*(inv_T(T_true) @ T)[[1, 0], 0])
    assert yaw == pytest.approx(offset, abs=np.deg2rad(0.3))
    assert calib.encoder.backlash_rad == pytest.approx(np.deg2rad(0.4), abs=np.deg2rad(0.1))
    assert calib.n_views_used == 15 and calib.n_views_skipped == 0
    assert calib.depth_check is None  # the fake camera has no depth
    assert calib.camera.serial == "F1" and calib.camera.width == 640
    np.testing.assert_allclose(calib.axis_residuals.board_offset_m, (0.015, -0.01), atol=0.001)

    path = write_rig(tmp_path, calib)
    assert path == tmp_path / "rig.json"
    data = json.loads(path.read_text())
    assert np.asarray(data["T_cam_table"]).shape == (4, 4)
    for key in (
        "reprojection_rms_px",
        "axis_residuals",
        "encoder",
        "camera",
        "n_views_used",
        "n_views_skipped",
        "created",
        "board",
        "warnings",
    ):
        assert key in data
    back = read_rig(tmp_path)
    assert back == calib
    cam = rig.camera
    assert load_rig(tmp_path, cam.describe(), INTR) == calib


def test_load_rig_refuses_another_camera(tmp_path: Path) -> None:
    rig, _ = fake_rig()
    views = []
    with rig:
        rig.stage.place_board(board_image(SPEC, 3000)[1])
        for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            rig.turntable.rotate_to(t)
            views.append(CalibView(rig.camera.read().color, t))
    calib = calibrate_views(views, INTR, rig.camera.describe(), CalibConfig())
    write_rig(tmp_path, calib)
    desc = {"backend": "fake", "model": "F", "serial": "F1"}
    assert load_rig(tmp_path, desc, INTR).T_cam_table == calib.T_cam_table
    with pytest.raises(CalibrationError, match="serial"):
        load_rig(tmp_path, {**desc, "serial": "OTHER"}, INTR)
    with pytest.raises(CalibrationError, match="backend"):
        load_rig(tmp_path, {**desc, "backend": "realsense"}, INTR)
    with pytest.raises(CalibrationError, match="320x240"):
        load_rig(tmp_path, desc, INTR.scaled(320, 240))
    with pytest.raises(CalibrationError, match="intrinsics"):
        load_rig(tmp_path, desc, replace(INTR, fx=630.0))
    with pytest.raises(CalibrationError, match="enroll calibrate"):
        load_rig(tmp_path / "elsewhere", desc, INTR)
    (tmp_path / "rig.json").write_text('{"T_cam_table": 3}')
    with pytest.raises(CalibrationError, match="not a valid"):
        read_rig(tmp_path)


def test_too_few_detections_is_a_clear_error() -> None:
    rig, _ = fake_rig()
    views = []
    with rig:
        rig.stage.place_board(board_image(SPEC, 3000)[1])
        for i, t in enumerate(np.linspace(0, 2 * np.pi, 12, endpoint=False)):
            rig.turntable.rotate_to(t)
            color = rig.camera.read().color
            if i % 2:
                color = np.full_like(color, 30)  # lights off
            views.append(CalibView(color, t))
    with pytest.raises(CalibrationError, match=r"only 6 of 12 .*light.*focus.*flat"):
        calibrate_views(views, INTR, {}, CalibConfig())


def test_a_board_that_moved_is_not_written_silently() -> None:
    rig, _ = fake_rig()
    views = []
    with rig:
        rig.stage.place_board(board_image(SPEC, 3000)[1])
        cam = rig.camera
        assert isinstance(cam, FakeCamera)
        for i, t in enumerate(np.linspace(0, 2 * np.pi, 12, endpoint=False)):
            if i == 6:  # someone bumped the board half way
                cam.T_table_board_at0 = make_T(rot_z(0.05), [0.02, 0.01, 0.0])
            rig.turntable.rotate_to(t)
            views.append(CalibView(cam.read().color, t))
    with pytest.raises(CalibrationError, match="poor"):
        calibrate_views(views, INTR, {}, CalibConfig())


def plane_depth(T_cam_board: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H, W) float32 depth of the board's (infinite) plane at every pixel."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    n, t = T_cam_board[:3, 2], T_cam_board[:3, 3]
    return (n @ t / (rays @ n)).astype(np.float32)


@pytest.mark.parametrize("bias_m, warned", [(0.0, False), (0.005, True)])
def test_depth_check_measures_a_depth_bias(bias_m: float, warned: bool) -> None:
    rig, T_cam_table = fake_rig()
    views = []
    with rig:
        rig.stage.place_board(board_image(SPEC, 3000)[1])
        cam = rig.camera
        assert isinstance(cam, FakeCamera)
        for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            rig.turntable.rotate_to(t)
            T = T_cam_table @ make_T(rot_z(t), np.zeros(3)) @ cam.T_table_board_at0
            views.append(CalibView(cam.read().color, t, depth_m=plane_depth(T, INTR) + bias_m))
    calib = calibrate_views(views, INTR, {}, CalibConfig())
    assert calib.depth_check is not None and calib.depth_check.n >= 12 * 20
    assert calib.depth_check.median_mm == pytest.approx(bias_m * 1000, abs=0.3)
    assert any("depth" in w for w in calib.warnings) == warned
    assert RigCalibration.from_json(calib.to_json()) == calib


def test_too_few_stops_are_refused_before_turning() -> None:
    with pytest.raises(CalibrationError, match="--angles 12 or more"):
        CalibConfig(n_angles=8)


@pytest.mark.parametrize("n, back", [(12, 3), (16, 4), (3, 0), (5, 4)])
def test_schedule_directions_match_the_motion(n: int, back: int) -> None:
    stops = schedule(CalibConfig(n_angles=n, n_return=back, min_views=min(n, 12)))
    assert sum(d > 0 for _, d in stops) == n
    prev = 0.0  # home
    for angle, direction in stops:
        assert np.sign(angle - prev) == direction
        prev = angle
    fwd = [a for a, d in stops if d > 0]
    assert np.ptp(fwd) == pytest.approx(2 * np.pi * (n - 1) / n)
