"""The pose network's crop: where the window sits, the red encoding, the xy target.

Pixel coordinates are OpenCV's: (u, v), pixel centres at integers. A crop of size S whose pixel
(0, 0) is the image's pixel (x0, y0) has the intrinsics `inplane.crop_intrinsics(K, x0, y0)` and
its centre at crop pixel c = ((S − 1)/2, (S − 1)/2). The target for an object origin projecting
to crop pixel p is xy = (p − c) / (S / 2), in [−1, 1] for an origin inside the crop.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from enroll.synth.blend import copy_masked


def crop_origin(p: np.ndarray, jitter: np.ndarray, size: int) -> tuple[int, int]:
    """(x0, y0): integer top-left pixel of the crop centred on p (2,) + jitter (2,), rounded
    half to even (np.rint's rule)."""
    # plain floats (one crop per sample): Python's round() is np.rint's half-to-even
    (px, py), (jx, jy) = np.asarray(p, np.float64).tolist(), np.asarray(jitter, np.float64).tolist()
    h = (size - 1) / 2
    return int(round(px + jx - h)), int(round(py + jy - h))


def xy_target(p_crop: np.ndarray, size: int) -> np.ndarray:
    """(2,) float32: crop pixel p (2,) as the network's xy in [-1, 1]."""
    px, py = np.asarray(p_crop, np.float64).tolist()
    h, r = (size - 1) / 2, size / 2
    return np.array([(px - h) / r, (py - h) / r], np.float32)


def xy_to_pixel(xy: np.ndarray, size: int) -> np.ndarray:
    """Inverse of `xy_target`: (..., 2) crop pixels."""
    return np.asarray(xy, np.float64) * (size / 2) + (size - 1) / 2


def red_encode(
    rgb: np.ndarray,
    mask: np.ndarray,
    beta: float,
    color: tuple[int, int, int],
    box: tuple[int, int, int, int] | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's focus encoding: pixels outside the mask pushed towards `color`.

    out = m·img + (1 − m)·((1 − β)·img + β·color); rgb (S, S, 3) uint8, mask (S, S) bool or
    uint8 (nonzero = inside). Rounded to nearest; inside the mask the pixels are untouched.
    box: (x0, y0, x1, y1) holding every mask pixel, if known (less to copy back). out: a
    contiguous (S, S, 3) uint8 array to write into (not `rgb`), else a new one.
    """
    solid = _solid(rgb.shape, tuple(color))
    if out is None:
        out = cv2.addWeighted(rgb, 1.0 - beta, solid, beta, 0.0)
    else:
        got = cv2.addWeighted(rgb, 1.0 - beta, solid, beta, 0.0, dst=out)
        if got is not out:  # OpenCV could not write into it
            out[...] = got
    x0, y0, x1, y1 = box if box is not None else (0, 0, rgb.shape[1], rgb.shape[0])
    copy_masked(rgb[y0:y1, x0:x1], mask[y0:y1, x0:x1], out[y0:y1, x0:x1])
    return out


@functools.lru_cache(maxsize=4)
def _solid(shape: tuple[int, ...], color: tuple[int, int, int]) -> np.ndarray:
    a = np.empty(shape, np.uint8)
    a[:] = np.asarray(color, np.uint8)
    a.flags.writeable = False
    return a


def red_decode(
    rgb: np.ndarray, mask: np.ndarray, beta: float, color: tuple[int, int, int]
) -> np.ndarray:
    """Undo `red_encode` (to within 0.5 / (1 − β) levels of the rounding): the raw crop."""
    out = rgb.copy()
    if beta >= 1.0:
        return out  # nothing of the image is left outside the mask
    outside = ~mask
    px = rgb[outside].astype(np.float32)
    raw = (px - np.float32(beta) * np.asarray(color, np.float32)) / np.float32(1.0 - beta)
    out[outside] = np.clip(raw + 0.5, 0, 255).astype(np.uint8)
    return out


def window(img: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """The (size, size[, C]) window of img with top-left (x0, y0), zero outside the image."""
    h, w = img.shape[:2]
    out = np.zeros((size, size) + img.shape[2:], img.dtype)
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + size, w), min(y0 + size, h)
    if xa < xb and ya < yb:
        out[ya - y0 : yb - y0, xa - x0 : xb - x0] = img[ya:yb, xa:xb]
    return out
