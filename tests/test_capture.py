"""The capture loop on the simulated rig: layout, truth, interruptions, resume, bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rigs import SMALL

from enroll.capture.capture import CaptureConfig, capture_object, view_angles
from enroll.dataset import ObjectDir, matrix_rows, read_json
from enroll.devices.mock import MockRigConfig, make_mock_rig
from enroll.errors import DeviceDisconnectedError, DeviceTimeoutError, StorageError
from enroll.geometry import inv_T, rot_z, rotation_angle
from enroll.scoring import mask_iou


def _rig(**kw):  # type: ignore[no-untyped-def]
    rig = make_mock_rig(MockRigConfig(intrinsics=SMALL, **kw))
    rig.connect()
    return rig


def _config(root: Path, **kw) -> CaptureConfig:  # type: ignore[no-untyped-def]
    return CaptureConfig(
        **{"object": "epsom_salts", "root": root, "sequences": 2, "views": 4, **kw}
    )


def test_capture_writes_complete_sequences_with_truth(tmp_path: Path) -> None:
    rig = _rig()
    result = capture_object(rig, _config(tmp_path))
    rig.close()
    obj = ObjectDir(tmp_path, "epsom_salts")
    assert [s.index for s in obj.sequences()] == [0, 1]
    assert [r.index for r in result.captured] == [0, 1]
    assert obj.record() is not None and obj.record().class_id == 1
    first_poses = []
    for seq in obj.sequences():
        rec = seq.record()
        assert rec.complete and len(rec.views) == 4
        assert rec.camera.width == 320 and rec.camera.depth_scale == pytest.approx(0.000125)
        assert rec.backend["camera"]["backend"] == "mock"
        # measured angles follow the commanded ones within the encoder's error
        measured = np.array([v.angle_rad for v in rec.views])
        np.testing.assert_allclose(measured, view_angles(4), atol=np.deg2rad(0.5))
        bg_color, bg_depth = seq.load_background()
        assert bg_color.shape == (240, 320, 3) and bg_depth.dtype == np.uint16
        gt = seq.load_ground_truth()
        assert gt is not None and len(gt["views"]) == 4
        T_cam_table = np.array(gt["T_cam_table"])
        for v in rec.views:
            assert seq.load_color(v).shape == (240, 320, 3)
            assert seq.load_depth(v).dtype == np.uint16
            mask = seq.load_mask(v)
            assert mask_iou(mask, seq.load_gt_mask(v.index)) > 0.85
        # The object turns with the plate: its pose in the table frame differs between views
        # exactly by the true plate rotation.
        T0 = np.array(gt["views"][0]["T_cam_obj"])
        a0 = gt["views"][0]["angle_rad_true"]
        for g in gt["views"][1:]:
            T_table_obj0 = inv_T(T_cam_table) @ T0
            T_table_obji = inv_T(T_cam_table) @ np.array(g["T_cam_obj"])
            expected = rot_z(g["angle_rad_true"] - a0) @ T_table_obj0[:3, :3]
            assert rotation_angle(expected.T @ T_table_obji[:3, :3]) < 1e-6
        # the plate's up direction seen in the object's own frame: what a resting pose is
        first_poses.append((inv_T(T_cam_table) @ T0)[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
    # a new sequence is a new resting pose
    assert np.arccos(np.clip(first_poses[0] @ first_poses[1], -1, 1)) > np.deg2rad(20)


def test_interrupted_capture_leaves_nothing_complete_and_resume_finishes(tmp_path: Path) -> None:
    # the background read + 4 views of seq 0 + 2 views of seq 1, then the cable comes out
    rig = _rig(disconnect_after_frames=7)
    with pytest.raises(DeviceDisconnectedError):
        capture_object(rig, _config(tmp_path))
    rig.close()
    obj = ObjectDir(tmp_path, "epsom_salts")
    assert [s.index for s in obj.sequences()] == [0]
    assert obj.partial(1).path.exists() and not (obj.partial(1).path / "sequence.json").exists()

    with pytest.raises(StorageError, match="--resume"):
        capture_object(_rig(), _config(tmp_path))
    rig = _rig()
    result = capture_object(rig, _config(tmp_path, resume=True))
    assert [r.index for r in result.captured] == [1] and result.already_complete == (0,)
    assert [s.index for s in obj.sequences()] == [0, 1]
    assert not obj.partial(1).path.exists()
    # resuming a finished object does nothing; overwriting redoes everything
    assert capture_object(rig, _config(tmp_path, resume=True)).captured == ()
    assert [r.index for r in capture_object(rig, _config(tmp_path, overwrite=True)).captured] == [
        0,
        1,
    ]


def test_stalled_plate_reports_the_angle_and_writes_nothing_complete(tmp_path: Path) -> None:
    rig = _rig(stall_at_rad=float(np.deg2rad(200)))
    with pytest.raises(DeviceTimeoutError, match=r"(199|200)\.\d+ deg"):
        capture_object(rig, _config(tmp_path, sequences=1))
    assert ObjectDir(tmp_path, "epsom_salts").sequences() == []


def test_full_disk_mid_sequence_leaves_no_complete_sequence(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import enroll.capture.capture as cap

    calls = {"n": 0}
    real = cap.write_png

    def filling(path, image):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 8:
            raise StorageError(f"cannot write {path}: No space left on device")
        real(path, image)

    monkeypatch.setattr(cap, "write_png", filling)
    with pytest.raises(StorageError, match="No space left"):
        capture_object(_rig(), _config(tmp_path, sequences=1))
    obj = ObjectDir(tmp_path, "epsom_salts")
    assert obj.sequences() == [] and not obj.sequence(0).path.exists()


def test_sequence_json_copies_calibration(tmp_path: Path) -> None:
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.02, 0.5]
    cfg = replace(_config(tmp_path, sequences=1, views=2), T_cam_table=matrix_rows(T))
    capture_object(_rig(), cfg)
    rec = read_json(ObjectDir(tmp_path, "epsom_salts").sequence(0).path / "sequence.json")
    np.testing.assert_allclose(rec["T_cam_table"], T)
