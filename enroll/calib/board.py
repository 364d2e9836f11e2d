"""The calibration board: a ChArUco sheet laid flat on the plate.

Board frame B (ours, not OpenCV's): origin at the centre of the printed sheet (which is the centre
of the chessboard grid: the margin is the same on all sides), x along the image's columns (right),
y along the image's rows *upwards*, z = x × y out of the printed face (up, towards the camera when
the board lies on the plate). Seen from above and laid as `devices.base.Board` says (image x along
table +x, image y along table -y), B coincides with the table frame at angle 0 up to an in-plane
offset. OpenCV's ChArUco frame has its origin at the grid's top-left corner, y down, z into the
sheet; `BoardSpec.object_points` converts.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from enroll.devices.base import Board
from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import atomic_path

#: the marker dictionaries a board may use (name -> cv2.aruco constant).
DICTIONARIES: dict[str, int] = {
    "DICT_4X4_50": cv2.aruco.DICT_4X4_50,
    "DICT_4X4_100": cv2.aruco.DICT_4X4_100,
    "DICT_5X5_50": cv2.aruco.DICT_5X5_50,
    "DICT_5X5_100": cv2.aruco.DICT_5X5_100,
    "DICT_6X6_50": cv2.aruco.DICT_6X6_50,
}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board's geometry.

    The default (7 x 5 squares of 30 mm, 22 mm 4x4 markers, 10 mm margin: a 230 x 170 mm sheet)
    fits a ~0.3 m plate and is detected at 640x480 from ~0.55 m: a square spans ~33 px there and a
    marker bit ~3.5 px. An odd number of rows keeps the pattern the same in every OpenCV version.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.022
    margin_m: float = 0.010
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.dictionary not in DICTIONARIES:
            raise InvalidInputError(
                f"unknown marker dictionary {self.dictionary!r}; use one of {sorted(DICTIONARIES)}"
            )
        if self.squares_x < 3 or self.squares_y < 3:
            raise InvalidInputError("a ChArUco board needs at least 3 x 3 squares")
        if not 0.0 < self.marker_m < self.square_m:
            raise InvalidInputError("the marker must be smaller than the square")
        if self.margin_m < 0:
            raise InvalidInputError("the margin cannot be negative")

    @property
    def marker_bits(self) -> int:
        """Cells along a marker's side inside its border (4 for DICT_4X4_*)."""
        return int(self.dictionary.split("_")[1].split("X")[0])

    @property
    def grid_size_m(self) -> tuple[float, float]:
        """(width, height) of the chessboard grid in metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def sheet_size_m(self) -> tuple[float, float]:
        """(width, height) of the printed sheet, margins included, in metres."""
        w, h = self.grid_size_m
        return w + 2 * self.margin_m, h + 2 * self.margin_m

    @property
    def n_corners(self) -> int:
        """Number of inner chessboard corners (what detection finds)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (its own frame: origin at grid top-left, y down)."""
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, d
        )

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float64 inner-corner positions in the board frame B (z = 0), by id."""
        w, h = self.grid_size_m
        p = np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        # Recompute from ids in float64: OpenCV stores the square length as float32.
        ids = np.arange(len(p))
        nx = self.squares_x - 1
        x = (ids % nx + 1) * self.square_m
        y = (ids // nx + 1) * self.square_m
        return np.stack([x - w / 2, h / 2 - y, np.zeros_like(x)], axis=1)

    def to_json(self) -> dict[str, object]:
        return {
            "squares_x": self.squares_x,
            "squares_y": self.squares_y,
            "square_m": self.square_m,
            "marker_m": self.marker_m,
            "margin_m": self.margin_m,
            "dictionary": self.dictionary,
        }

    @classmethod
    def from_json(cls, d: dict[str, object]) -> BoardSpec:
        return cls(
            squares_x=int(d["squares_x"]),  # type: ignore[arg-type]
            squares_y=int(d["squares_y"]),  # type: ignore[arg-type]
            square_m=float(d["square_m"]),  # type: ignore[arg-type]
            marker_m=float(d["marker_m"]),  # type: ignore[arg-type]
            margin_m=float(d["margin_m"]),  # type: ignore[arg-type]
            dictionary=str(d["dictionary"]),
        )


#: ~300 dpi: sharp when printed.
PRINT_PX_PER_M = 12_000.0


def board_image(
    spec: BoardSpec = BoardSpec(), px_per_m: float = PRINT_PX_PER_M
) -> tuple[np.ndarray, Board]:
    """Render the sheet: ((H, W, 3) uint8 RGB image, the `Board` to hand to `Stage.place_board`).

    The image covers exactly `spec.sheet_size_m` (margins white), so printing it at that size
    (`px_per_m` pixels per metre; the default is ~300 dpi) gives the right scale.
    """
    if px_per_m <= 0:
        raise InvalidInputError("px_per_m must be positive")
    sq_px = spec.square_m * px_per_m
    if sq_px < 8:
        raise InvalidInputError(f"px_per_m={px_per_m:g} leaves only {sq_px:.1f} px per square")
    # Render the grid at an integer number of pixels per square so that square edges are crisp,
    # then pad with the margin.
    sq = int(round(sq_px))
    grid_w, grid_h = spec.squares_x * sq, spec.squares_y * sq
    grid = spec.cv_board().generateImage((grid_w, grid_h), marginSize=0, borderBits=1)
    m = int(round(spec.margin_m / spec.square_m * sq))
    gray = cv2.copyMakeBorder(grid, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    rgb = np.ascontiguousarray(np.repeat(gray[:, :, None], 3, axis=2))
    # Physical size from the pixels actually drawn, so rounding never changes the scale.
    scale = spec.square_m / sq
    size = (rgb.shape[1] * scale, rgb.shape[0] * scale)
    return rgb, Board(image=rgb, size_m=size)


def write_board_image(
    path: Path, spec: BoardSpec = BoardSpec(), px_per_m: float = PRINT_PX_PER_M
) -> Path:
    """Write the printable board as PNG with its resolution recorded (pHYs); returns `path`.

    Print at 100 % scale ("actual size"): the PNG says `px_per_m`, so the squares come out at
    `spec.square_m`. Measure one and check; a wrong scale shifts the table origin.
    """
    from PIL import Image  # a core dependency; imported here as only this function needs it

    img, _ = board_image(spec, px_per_m)
    path = Path(path)
    dpi = px_per_m * 0.0254
    if path.is_dir():
        raise StorageError(f"--board-image {path} is a folder: give the PNG file to write")
    with atomic_path(path, suffix=".png") as tmp:  # whole or not at all; StorageError
        Image.fromarray(img).save(tmp, format="PNG", dpi=(dpi, dpi))
    return path
