"""Small simulated rigs, quick enough for many tests."""

from __future__ import annotations

from enroll.devices.base import Intrinsics

# 320x240 keeps rendering cheap; the lens is the mock's SR300-like one scaled down.
SMALL = Intrinsics(320, 240, 307.5, 307.5, 159.5, 119.5)


def capture_small(root, name: str, sequences: int, seed: int, views: int = 8):
    """`sequences` sequences of `views` views at 320x240 of demo object `name` into `root`, with
    the simulator's T_cam_table (a ChArUco fit needs more pixels than 320x240 give). Returns
    (ObjectDir, T_cam_table (4, 4), the rig's MockWorld) after the rig is closed."""
    from enroll.capture.capture import CaptureConfig, capture_object
    from enroll.dataset import ObjectDir, matrix_rows
    from enroll.devices.mock import MockRigConfig, SR300_COLOR_640x480, make_mock_rig

    rig = make_mock_rig(
        MockRigConfig(seed=seed, object=name, intrinsics=SR300_COLOR_640x480.scaled(320, 240))
    )
    with rig:
        rig.stage.clear()
        rig.camera.read()
        T = rig.camera.ground_truth().T_cam_table  # type: ignore[attr-defined]
        config = CaptureConfig(
            object=name, root=root, sequences=sequences, views=views, T_cam_table=matrix_rows(T)
        )
        capture_object(rig, config)
        world = rig.camera.world  # type: ignore[attr-defined]
    return ObjectDir(root, name), T, world
