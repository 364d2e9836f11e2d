"""Pasting a warped cut-out over a scene: hard, or with its own rim feathered into the scene."""

from __future__ import annotations

import functools

import cv2
import numpy as np


def blend_cutout(
    cutout: np.ndarray,
    silhouette: np.ndarray,
    under: np.ndarray,
    blend: str,
    feather_px: float,
    out: np.ndarray | None = None,
    pad: tuple[int, int, int, int] = (0, 0, 0, 0),
) -> np.ndarray:
    """The (H, W, 3) uint8 `cutout` over the (H, W, 3) uint8 `under`, where `silhouette` (H, W)
    bool is set; into `out` (which may be `under` itself), else a new array.

    "feather" fades the object's own rim into the scene (hard paste edges are a shortcut a
    network learns), so no pixel outside the silhouette takes colour from the source view;
    anything else, or feather_px 0, pastes hard. The feather's weight of the cut-out is
    alpha = min(2 · blur(silhouette), 1) inside the silhouette (Gaussian blur, sigma
    feather_px) and 0 outside: only the rim pixels where the blur is under 1/2 mix the two.

    pad (top, bottom, left, right): the silhouette is a window of a larger image whose
    silhouette is zero around it; the blur sees that many zero rows and columns beyond each
    edge (the image's own border, reflected, after them). With `pad_for` of the window, the
    feather is the larger image's; (0, 0, 0, 0) blurs the window as the whole image.
    """
    rim = None
    if blend == "feather" and feather_px > 0:
        m8 = silhouette.view(np.uint8)
        top, bottom, left, right = pad
        if top or bottom or left or right:
            m8 = cv2.copyMakeBorder(m8, top, bottom, left, right, cv2.BORDER_CONSTANT, value=0)
        b = _blur(m8, feather_px)
        if top or bottom or left or right:
            b = b[top : top + silhouette.shape[0], left : left + silhouette.shape[1]]
        mixed = silhouette & (b < 0.5)
        if cv2.countNonZero(mixed.view(np.uint8)):
            xy = cv2.findNonZero(mixed.view(np.uint8)).reshape(-1, 2)  # few: np.nonzero scans twice
            rim = (xy[:, 1], xy[:, 0])
            alpha = b[rim] * np.float32(2.0)
            alpha = alpha.reshape(-1, 1)
            under_rim = under[rim].reshape(-1, 1, 3)  # before `out` may overwrite it
    if out is None:
        out = under.copy()
    elif out is not under:
        out[...] = under
    copy_masked(cutout, silhouette, out)
    if rim is not None:
        # OpenCV's weighted blend on the rim pixels alone: out = (c·α + u·(1 − α)) / (1 + 1e-5)
        mix = cv2.blendLinear(cutout[rim].reshape(-1, 1, 3), under_rim, alpha, 1.0 - alpha)
        out[rim] = mix.reshape(-1, 3)
    return out


def feather_radius(sigma: float) -> int:
    """Pixels each way the feather's blur (sigma) reaches: OpenCV's kernel for float images."""
    return len(_kernel(sigma)) // 2


def pad_for(
    box: tuple[int, int, int, int], width: int, height: int, sigma: float
) -> tuple[int, int, int, int]:
    """`blend_cutout`'s pad for the window box (x0, y0, x1, y1) of a width x height image:
    the blur's reach, or less where the image's edge comes first."""
    x0, y0, x1, y1 = box
    r = feather_radius(sigma)
    return min(y0, r), min(height - y1, r), min(x0, r), min(width - x1, r)


def _blur(mask01: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) float32 GaussianBlur(mask01.astype(float32), sigma) of a 0/1 uint8 image: filtered
    from the bytes (no float copy to make first) with OpenCV's kernel and border for float
    images (ksize round(8 sigma + 1) | 1, reflect-101), which gives the very same floats for
    kernels of 7 taps and more (measured; 3 and 5 taps take another path, kept)."""
    k = _kernel(sigma)
    if len(k) < 7:
        return cv2.GaussianBlur(mask01.astype(np.float32), (0, 0), sigma)
    return cv2.sepFilter2D(mask01, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)


@functools.lru_cache(maxsize=8)
def _kernel(sigma: float) -> np.ndarray:
    ksize = (
        int(round(sigma * 8 + 1)) | 1
    )  # OpenCV's choice for float images (createGaussianKernels)
    return cv2.getGaussianKernel(ksize, sigma, cv2.CV_32F)


def copy_masked(src: np.ndarray, mask: np.ndarray, dst: np.ndarray) -> None:
    """dst[mask] = src[mask], in place; src and dst (H, W[, C]) of one dtype, mask (H, W) bool or
    uint8 (nonzero = copy). dst may be a window (a view) of a larger image.

    OpenCV's copyTo: numpy's masked copy with a broadcast mask costs about 100 times more.
    """
    out = cv2.copyTo(src, mask.view(np.uint8), dst)
    if out is not dst:  # OpenCV could not write into the view itself
        dst[...] = out
