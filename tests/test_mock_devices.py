"""Mock turntable, stage and camera behaviour: determinism, resting poses, failures."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.devices.mock import MockRigConfig, demo_mesh, make_mock_rig
from enroll.errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError
from enroll.geometry import inv_T, rot_z, transform_points

SMALL = MockRigConfig().intrinsics.scaled(320, 240)
TICK = 2 * math.pi / 4096


def _rig(**kw):
    kw.setdefault("intrinsics", SMALL)
    rig = make_mock_rig(MockRigConfig(**kw))
    rig.connect()
    return rig


def _capture(rig, angles=(0.0, 0.9)) -> list:
    out = []
    rig.stage.place_object(0)
    for a in angles:
        rig.turntable.rotate_to(a)
        out.append(rig.camera.read())
    return out


def test_same_seed_gives_identical_frames_and_another_seed_differs() -> None:
    a = _capture(_rig(seed=11, object="hand_weight"))
    b = _capture(_rig(seed=11, object="hand_weight"))
    c = _capture(_rig(seed=12, object="hand_weight"))
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.color, fb.color) and np.array_equal(fa.depth, fb.depth)
        assert fa.timestamp == fb.timestamp
    assert not np.array_equal(a[1].color, c[1].color)
    assert not np.array_equal(a[0].depth, c[0].depth)


def test_consecutive_frames_have_fresh_noise() -> None:
    rig = _rig(seed=3)
    f1, f2 = rig.camera.read(), rig.camera.read()
    assert not np.array_equal(f1.color, f2.color)
    assert f2.timestamp > f1.timestamp
    diff = np.abs(f1.color.astype(int) - f2.color.astype(int))
    assert diff.mean() < 6  # noise, not a different picture


def _table_pose(rig) -> np.ndarray:
    rig.camera.read()
    gt = rig.camera.ground_truth()
    T_table_obj = inv_T(gt.T_cam_table) @ gt.T_cam_obj
    T_plate_obj = np.eye(4)
    T_plate_obj[:3, :3] = rot_z(-gt.plate_angle_rad)
    return T_plate_obj @ T_table_obj


@pytest.mark.parametrize("name", ["epsom_salts", "hand_weight", "reynolds_wrap", "utility_brush"])
def test_sequences_rest_differently_on_the_plate(name: str) -> None:
    rig = _rig(object=name, seed=1)
    mesh = demo_mesh(name)
    ups, spots = [], []
    for s in range(2):
        rig.stage.place_object(s)
        rig.turntable.rotate_to(0.5 * s)
        T = _table_pose(rig)  # mesh frame in the plate frame
        pts = transform_points(T, mesh.vertices)
        assert abs(pts[:, 2].min()) < 1e-6  # resting on the plate's top, not in it
        assert np.linalg.norm(pts[:, :2].mean(axis=0)) < 0.06  # near the centre
        ups.append(T[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
        spots.append(T[:2, 3])
    angle = math.degrees(math.acos(np.clip(ups[0] @ ups[1], -1.0, 1.0)))
    assert angle > 15.0  # a different face down
    assert not np.allclose(spots[0], spots[1])


def test_same_sequence_twice_is_the_same_pose() -> None:
    rig = _rig(object="utility_brush")
    rig.stage.place_object(2)
    a = _table_pose(rig)
    rig.stage.place_object(0)
    rig.stage.place_object(2)
    assert np.allclose(a, _table_pose(rig))


@settings(max_examples=40, deadline=None)
@given(st.floats(min_value=-20.0, max_value=20.0, allow_nan=False))
def test_encoder_reads_the_true_angle_to_a_few_ticks(goal: float) -> None:
    rig = make_mock_rig(MockRigConfig(intrinsics=SMALL.scaled(32, 24)))
    rig.turntable.connect()
    measured = rig.turntable.rotate_to(goal, timeout_s=60.0)
    assert measured == rig.turntable.angle()
    assert abs(measured / TICK - round(measured / TICK)) < 1e-6  # whole ticks
    true = rig.camera.world.true_angle
    assert abs(true - goal) < 0.004  # settles close to the goal
    assert abs(measured - true) < TICK / 2 + 0.002


def test_home_returns_near_zero() -> None:
    rig = _rig()
    rig.turntable.rotate_to(4.0)
    rig.turntable.home()
    assert abs(rig.turntable.angle()) < 0.003


def test_stall_stops_at_the_angle_and_says_where() -> None:
    rig = _rig(stall_at_rad=1.0)
    rig.turntable.rotate_to(0.5)
    with pytest.raises(DeviceTimeoutError, match=r"57\.\d+ deg"):
        rig.turntable.rotate_to(2.0)
    assert abs(rig.turntable.angle() - 1.0) < 0.003
    rig.camera.read()
    assert rig.camera.ground_truth().plate_angle_rad == pytest.approx(1.0)
    with pytest.raises(DeviceTimeoutError):  # still blocked in that direction
        rig.turntable.rotate_to(1.5)
    assert rig.turntable.rotate_to(0.2) == pytest.approx(0.2, abs=0.003)  # back is free


def test_slow_move_times_out_with_the_angle_reached() -> None:
    rig = _rig(turntable_speed_rad_s=1.0)
    with pytest.raises(DeviceTimeoutError, match="within 0.5 s"):
        rig.turntable.rotate_to(3.0, timeout_s=0.5)
    assert abs(rig.turntable.angle() - 0.5) < 0.003


def test_camera_disconnects_after_the_configured_frames() -> None:
    rig = _rig(disconnect_after_frames=2)
    rig.camera.read()
    rig.camera.read()
    with pytest.raises(DeviceDisconnectedError):
        rig.camera.read()


def test_reading_before_connect_is_a_device_error() -> None:
    rig = make_mock_rig(MockRigConfig(intrinsics=SMALL))
    with pytest.raises(DeviceError):
        rig.camera.read()
    with pytest.raises(DeviceError):
        rig.turntable.rotate_to(1.0)
    with pytest.raises(DeviceError):
        rig.camera.ground_truth()


def test_describe_names_backend_seed_and_object() -> None:
    rig = _rig(seed=42, object="reynolds_wrap")
    cam, tt = rig.camera.describe(), rig.turntable.describe()
    assert cam["backend"] == tt["backend"] == "mock"
    assert cam["seed"] == "42" and cam["object"] == "reynolds_wrap"
    assert all(isinstance(v, str) for v in {**cam, **tt}.values())


def test_rig_context_manager_connects_and_closes() -> None:
    rig = make_mock_rig(MockRigConfig(intrinsics=SMALL))
    with rig:
        rig.camera.read()
    with pytest.raises(DeviceError):
        rig.camera.read()


def test_realtime_turntable_takes_the_motion_time() -> None:
    rig = _rig(realtime=True, turntable_speed_rad_s=10.0)
    start = time.perf_counter()
    rig.turntable.rotate_to(0.6)
    assert time.perf_counter() - start >= 0.055
    fast = _rig(turntable_speed_rad_s=10.0)
    start = time.perf_counter()
    fast.turntable.rotate_to(0.6)
    assert time.perf_counter() - start < 0.05
    assert fast.camera.read().timestamp == pytest.approx(0.06, abs=1e-3)  # simulated clock
