"""Camera-to-turntable calibration with a ChArUco board lying on the plate.

write_board_image(path)                    # print it, lay it flat on the plate
calib = calibrate(rig, CalibConfig())      # turn, detect, fit
write_rig(root, calib)                     # <root>/rig.json
load_rig(root, camera.describe(), intr)    # at capture time: refuses another camera's file
"""

from enroll.calib.board import BoardSpec, board_image, write_board_image
from enroll.calib.calibrate import CalibConfig, CalibView, calibrate, calibrate_views
from enroll.calib.detect import BoardDetector, Detection, detect_board
from enroll.calib.fit import EncoderCheck, TurntableFit, fit_turntable
from enroll.calib.rigfile import (
    CalibrationError,
    CameraIdentity,
    DepthCheck,
    RigCalibration,
    load_rig,
    read_rig,
    rig_path,
    write_rig,
)

__all__ = [
    "BoardDetector",
    "BoardSpec",
    "CalibConfig",
    "CalibView",
    "CalibrationError",
    "CameraIdentity",
    "DepthCheck",
    "Detection",
    "EncoderCheck",
    "RigCalibration",
    "TurntableFit",
    "board_image",
    "calibrate",
    "calibrate_views",
    "detect_board",
    "fit_turntable",
    "load_rig",
    "read_rig",
    "rig_path",
    "write_board_image",
    "write_rig",
]
