"""Find the ChArUco board in one colour image and estimate its pose (PnP on the inner corners)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from enroll.calib.board import BoardSpec
from enroll.devices.base import Intrinsics
from enroll.geometry import make_T

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Detection:
    """The board seen in one image.

    ids: (N,) int corner ids (index into `BoardSpec.object_points()`).
    image_points: (N, 2) float64 pixel positions of those corners.
    object_points: (N, 3) float64 the same corners in the board frame B (z = 0).
    T_cam_board: (4, 4) PnP pose of B in the camera frame.
    rms_px: PnP reprojection RMS in pixels.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    T_cam_board: np.ndarray
    rms_px: float

    @property
    def n(self) -> int:
        return len(self.ids)


class BoardDetector:
    """Reusable detector for one board spec (building the OpenCV objects once)."""

    def __init__(self, spec: BoardSpec, min_corners: int = 8) -> None:
        self.spec = spec
        self.min_corners = max(4, min_corners)
        self._board = spec.cv_board()
        self._obj = spec.object_points()
        self._detector = cv2.aruco.CharucoDetector(self._board)

    def detect(self, color: np.ndarray, intrinsics: Intrinsics) -> Detection | None:
        """The board in a (H, W, 3) uint8 RGB (or (H, W) gray) image, or None when not found.

        None when fewer than `min_corners` corners are found, when they are (nearly) collinear
        (PnP would be ambiguous) or when PnP fails.
        """
        gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY) if color.ndim == 3 else color
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.reshape(-1).astype(np.int64)
        img = corners.reshape(-1, 2).astype(np.float64)
        obj = self._obj[ids]
        # Corners along one row or column constrain the pose poorly: demand a 2-D spread.
        sv = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(0), compute_uv=False)
        if sv[1] / np.sqrt(len(obj)) < 0.5 * self.spec.square_m:
            return None
        K = intrinsics.K
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
        rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(rvec)
        T = make_T(R, tvec.reshape(3))
        if T[2, 3] <= 0:
            return None
        return Detection(ids=ids, image_points=img, object_points=obj, T_cam_board=T, rms_px=rms)


def detect_board(
    color: np.ndarray, spec: BoardSpec, intrinsics: Intrinsics, min_corners: int = 8
) -> Detection | None:
    """One-shot `BoardDetector(spec, min_corners).detect(color, intrinsics)`."""
    return BoardDetector(spec, min_corners).detect(color, intrinsics)
