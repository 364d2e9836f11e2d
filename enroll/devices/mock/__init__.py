"""The simulated rig: a ray-traced SR300, a turntable and a stage sharing one world.

rig = make_mock_rig(MockRigConfig(object="hand_weight", seed=3))
with rig:
    rig.stage.place_object(0)
    rig.turntable.rotate_to(0.3)
    frame = rig.camera.read()
    truth = rig.camera.ground_truth()
"""

from __future__ import annotations

from enroll.devices.base import Rig
from enroll.devices.mock.camera import MockCamera
from enroll.devices.mock.config import MockRigConfig, SR300_COLOR_640x480
from enroll.devices.mock.objects import DEMO_OBJECTS, SPECULAR_KEY, demo_mesh, load_model
from enroll.devices.mock.stage import MockStage
from enroll.devices.mock.turntable import MockTurntable
from enroll.devices.mock.world import MockWorld, camera_pose

__all__ = [
    "DEMO_OBJECTS",
    "SPECULAR_KEY",
    "MockCamera",
    "MockRigConfig",
    "MockStage",
    "MockTurntable",
    "MockWorld",
    "SR300_COLOR_640x480",
    "camera_pose",
    "demo_mesh",
    "load_model",
    "make_mock_rig",
]


def make_mock_rig(config: MockRigConfig | None = None) -> Rig:
    """A Rig(camera, turntable, stage) over one simulated world; the plate starts empty at 0.

    `config` defaults to MockRigConfig() (epsom salts, seed 0, 640x480, noisy sensor).

    Raises InvalidInputError for an unknown demo object or an unreadable model file.
    """
    world = MockWorld(config if config is not None else MockRigConfig())
    return Rig(camera=MockCamera(world), turntable=MockTurntable(world), stage=MockStage(world))
