"""Calibration end to end on the simulated rig (ray-traced board on the turning plate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from enroll.calib import CalibConfig, CalibrationError, calibrate, load_rig, write_rig
from enroll.devices.mock import MockRigConfig, make_mock_rig
from enroll.devices.select import RigOptions, make_rig
from enroll.geometry import inv_T


@pytest.fixture(scope="module")
def calibrated() -> tuple[object, np.ndarray, dict[str, str], object]:
    rig = make_mock_rig(MockRigConfig(seed=7))
    with rig:
        calib = calibrate(rig, CalibConfig(n_angles=12, n_return=3))
        truth = rig.camera.ground_truth()  # type: ignore[attr-defined]
        frame = rig.camera.read()
        desc = rig.camera.describe()
    return calib, truth.T_cam_table, desc, frame.intrinsics


def test_mock_calibration_meets_the_quality_bar(calibrated: tuple) -> None:
    calib, T_true, _, _ = calibrated
    T = calib.T_cam_table_array
    axis_err = np.rad2deg(np.arccos(np.clip(T[:3, 2] @ T_true[:3, 2], -1.0, 1.0)))
    assert axis_err < 0.3
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.001
    # The mock's board is laid upright and its encoder has no offset: x agrees too.
    d = inv_T(T_true) @ T
    assert abs(np.rad2deg(np.arctan2(d[1, 0], d[0, 0]))) < 0.3
    assert calib.reprojection_rms_px < 0.5
    assert calib.n_views_used + calib.n_views_skipped == 15
    assert calib.n_views_used >= 12
    assert calib.encoder.residual_max_rad < np.deg2rad(0.2)
    assert calib.warnings == ()
    # The simulated depth is registered to colour: no bias at the board.
    assert calib.depth_check is not None and abs(calib.depth_check.median_mm) < 1.0


def test_rig_file_belongs_to_the_mock_camera(calibrated: tuple, tmp_path: Path) -> None:
    calib, _, desc, intr = calibrated
    write_rig(tmp_path, calib)
    assert load_rig(tmp_path, desc, intr) == calib
    other = make_mock_rig(MockRigConfig(seed=8)).camera.describe()
    with pytest.raises(CalibrationError, match="serial"):
        load_rig(tmp_path, other, intr)
    # the same camera stood nearer: its calibration no longer holds
    moved = make_mock_rig(MockRigConfig(seed=7, camera_distance_m=0.35)).camera.describe()
    with pytest.raises(CalibrationError, match="another camera"):
        load_rig(tmp_path, moved, intr)


def test_the_camera_stands_where_the_rig_options_put_it() -> None:
    look_at = np.array([0.0, 0.0, MockRigConfig().camera_target_height_m])
    for d in (None, 0.35, 0.8):
        rig = make_rig(RigOptions(backend="mock", camera_distance=d), lambda _m: None)
        with rig:
            rig.camera.read()
            T_cam_table = rig.camera.ground_truth().T_cam_table  # type: ignore[attr-defined]
        centre = inv_T(T_cam_table)[:3, 3]  # the camera in the table frame
        want = MockRigConfig().camera_distance_m if d is None else d
        assert abs(np.linalg.norm(centre - look_at) - want) < 1e-6


def test_a_second_calibration_of_one_root_is_refused(tmp_path: Path) -> None:
    """One rig.json writer: while another process holds the root's lock, calibrate is refused
    at once, before the plate turns, naming the holder."""
    import subprocess
    import sys

    from enroll.calib.session import run_calibration
    from enroll.errors import BusyError

    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from enroll.fileio import writer_lock\n"
            f"with writer_lock({str(tmp_path)!r}, 'enroll calibrate'):\n"
            "    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(
            BusyError, match=rf"in use by another enroll calibrate \(pid {holder.pid}"
        ):
            run_calibration(RigOptions(backend="mock"), tmp_path, ask=lambda m: None)
    finally:
        holder.kill()
        holder.wait()
    assert not (tmp_path / "rig.json").exists()
