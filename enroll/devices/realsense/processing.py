"""The SDK-free parts of the RealSense backend: stream-mode choice, colour conversion, depth median.

Kept apart from `camera.py` so they can be tested (and reasoned about) without pyrealsense2.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from enroll.errors import InvalidInputError

# Colour formats we can turn into RGB, best first (RGB8 needs no conversion).
COLOR_FORMATS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_FORMATS: tuple[str, ...] = ("z16",)


@dataclass(frozen=True)
class StreamMode:
    """One video mode a sensor offers: stream 'color' or 'depth', format name as librealsense
    spells it in lower case ('rgb8', 'z16', ...)."""

    stream: str
    width: int
    height: int
    fmt: str
    fps: int

    def __str__(self) -> str:
        return f"{self.width}x{self.height} {self.fmt} @{self.fps}"


def choose_mode(
    available: Iterable[StreamMode],
    stream: str,
    size: tuple[int, int],
    fps: int,
    formats: Sequence[str],
) -> StreamMode:
    """The mode to request for `stream` at `size` (width, height).

    Prefers the requested fps and the earliest usable format in `formats`; when the size is offered
    but not at `fps`, takes the nearest frame rate. Raises InvalidInputError naming the sizes the
    device offers when `size` is not among them.
    """
    modes = [m for m in available if m.stream == stream and m.fmt in formats]
    if not modes:
        raise InvalidInputError(
            f"the camera offers no {stream} stream in a usable format ({', '.join(formats)})"
        )
    same_size = [m for m in modes if (m.width, m.height) == tuple(size)]
    if not same_size:
        sizes = sorted({(m.width, m.height) for m in modes}, reverse=True)

        def rates(w: int, h: int) -> str:
            fps_set = sorted({m.fps for m in modes if (m.width, m.height) == (w, h)})
            return "/".join(str(f) for f in fps_set)

        listed = ", ".join(f"{w}x{h} (@{rates(w, h)} fps)" for w, h in sizes)
        raise InvalidInputError(
            f"the camera has no {size[0]}x{size[1]} {stream} mode; it offers: {listed}"
        )
    return min(same_size, key=lambda m: (abs(m.fps - fps), formats.index(m.fmt)))


def to_rgb(image: np.ndarray, fmt: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy (never a view: SDK buffers are recycled) of a colour image in
    librealsense format `fmt`."""
    if fmt in ("rgb8", "rgba8"):
        rgb = image[..., :3]
    elif fmt in ("bgr8", "bgra8"):
        rgb = image[..., 2::-1]
    else:
        raise InvalidInputError(f"unsupported colour format {fmt!r}")
    return np.array(rgb, dtype=np.uint8, order="C", copy=True)


def median_depth(stack: np.ndarray) -> np.ndarray:
    """Per-pixel median of N depth images, zeros (no depth) ignored.

    stack: (N, H, W) uint16. Returns (H, W) uint16: the median of a pixel's non-zero values, or 0
    where more than half of the N values are 0 (a pixel that is mostly missing stays missing rather
    than taking one stray reading). An even count of values gives the mean of the middle two,
    rounded half up.
    """
    stack = np.asarray(stack)
    if stack.ndim != 3:
        raise ValueError(f"expected (N, H, W), got shape {stack.shape}")
    n = stack.shape[0]
    if n == 1:
        return np.array(stack[0], dtype=np.uint16, copy=True)
    # Sort each pixel's N values with an odd-even transposition network of elementwise min/max:
    # for the small N used here it is several times faster than np.sort along axis 0.
    s = [np.array(stack[i], dtype=np.uint16, copy=True) for i in range(n)]
    tmp = np.empty_like(s[0])
    for r in range(n):
        for j in range(r % 2, n - 1, 2):
            np.minimum(s[j], s[j + 1], out=tmp)
            np.maximum(s[j], s[j + 1], out=s[j + 1])
            s[j], tmp = tmp, s[j]
    # Zeros sort first, so a pixel's k valid values are the last k of its sorted list.
    k = np.zeros(s[0].shape, np.int16)
    for x in stack:
        k += x != 0
    lo = (n - k) + (k - 1) // 2
    hi = (n - k) + k // 2
    a = s[0].astype(np.uint32)
    b = a.copy()
    for j in range(1, n):
        np.copyto(a, s[j], where=lo == j)
        np.copyto(b, s[j], where=hi == j)
    out = ((a + b + 1) // 2).astype(np.uint16)
    out[2 * k < n] = 0
    return out
