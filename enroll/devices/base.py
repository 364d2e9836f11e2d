"""The hardware contract: a `Camera`, a `Turntable` and a `Stage` (whoever puts things on the plate).

The capture and calibration code talk only to these protocols; each backend (mock, realsense,
dynamixel) lives in its own subpackage and imports its SDK lazily, in `connect()`.

Frames: the camera frame C is OpenCV's (x right, y down, z forward, metres). Angles are radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour image (depth is aligned to it), no distortion."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        return cls(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same lens at another resolution (pixel centres kept consistent)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
        )


@dataclass(frozen=True)
class RGBDFrame:
    """One aligned RGB-D frame.

    color: (H, W, 3) uint8, RGB order.
    depth: (H, W) uint16 in units of `depth_scale` metres, registered to the colour image; 0 = no depth.
    intrinsics: of the colour image, which depth shares.
    depth_scale: metres per depth unit (SR300: 1/8 mm = 0.000125).
    timestamp: seconds, the device's clock.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float
    timestamp: float

    def depth_m(self) -> np.ndarray:
        """(H, W) float32 depth in metres, NaN where there is none."""
        d = self.depth.astype(np.float32) * np.float32(self.depth_scale)
        d[self.depth == 0] = np.nan
        return d


@dataclass(frozen=True)
class GroundTruth:
    """What a simulated camera knows about its last frame.

    mask: (H, W) bool, pixels where the object is the nearest visible surface.
    T_cam_obj: (4, 4) pose of the object's mesh frame in the camera frame, or None (no object).
    T_cam_table: (4, 4) pose of the turntable frame in the camera frame.
    plate_angle_rad: the true plate angle (the encoder may report it with an error).
    """

    mask: np.ndarray
    T_cam_obj: np.ndarray | None
    T_cam_table: np.ndarray
    plate_angle_rad: float


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera whose depth is aligned to colour.

    `connect()` raises DeviceNotFoundError (nothing there), DeviceBusyError or MissingExtraError.
    `read()` blocks until the next frame; it raises DeviceTimeoutError when none comes and
    DeviceDisconnectedError when the device went away. `close()` is idempotent.
    """

    def connect(self) -> None: ...
    def read(self) -> RGBDFrame: ...
    def close(self) -> None: ...
    def describe(self) -> dict[str, str]:
        """Backend name, model, serial, firmware: written into sequence.json."""
        ...


@runtime_checkable
class GroundTruthCamera(Camera, Protocol):
    """A simulated camera that also tells the truth about its last frame."""

    def ground_truth(self) -> GroundTruth: ...


@runtime_checkable
class Turntable(Protocol):
    """A motorised plate turning about its vertical axis.

    Angles are radians, counter-clockwise seen from above (about the table frame's +z), and
    unwrapped: the plate may turn past 2π and `angle()` then reports more than 2π.
    `rotate_to` blocks until the plate stops at `angle_rad` and returns the *measured* angle;
    it raises DeviceTimeoutError (with the angle reached) when the plate stalls or the device
    stops answering within `timeout_s`.
    """

    def connect(self) -> None: ...
    def home(self) -> None:
        """Turn to the zero angle and wait; afterwards `angle()` is near 0."""
        ...

    def rotate_to(self, angle_rad: float, timeout_s: float = 10.0) -> float: ...
    def angle(self) -> float:
        """The measured (encoder) plate angle."""
        ...

    def close(self) -> None: ...
    def describe(self) -> dict[str, str]: ...


@dataclass(frozen=True)
class Board:
    """A flat calibration target: its printed image and its physical size.

    image: (H, W, 3) uint8 RGB, the whole printed sheet.
    size_m: (width, height) of the sheet in metres. Laid centred on the plate, image x along
    the table's +x and image y along the table's -y (the image is seen from above, upright).
    """

    image: np.ndarray = field(repr=False)
    size_m: tuple[float, float]


@runtime_checkable
class Stage(Protocol):
    """Whoever changes what stands on the plate: a person at a real rig, the simulator for mock.

    The capture code calls these between turns; each returns once the plate is ready.
    """

    def clear(self) -> None:
        """Make the plate empty (for the background frame)."""
        ...

    def place_object(self, sequence: int) -> None:
        """Put the object on the plate in a new resting pose for sequence `sequence` (0-based)."""
        ...

    def place_board(self, board: Board) -> None:
        """Lay the calibration board flat on the plate."""
        ...


@dataclass
class Rig:
    """The three devices of one capture rig. Not frozen: it owns open connections."""

    camera: Camera
    turntable: Turntable
    stage: Stage

    def connect(self) -> None:
        self.camera.connect()
        try:
            self.turntable.connect()
        except BaseException:
            self.camera.close()
            raise

    def close(self) -> None:
        try:
            self.turntable.close()
        finally:
            self.camera.close()

    def __enter__(self) -> Rig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
