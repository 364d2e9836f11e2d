"""Exact in-plane rotation: rotating the camera about its centre is a homography.

For a rotation R of the camera frame (R_new_old: points p_new = R · p_old) and output intrinsics
K_out (a crop's, say), a pixel x of the source image with intrinsics K moves to

    image:  x' ~ K_out · R · K⁻¹ · x
    pose:   R_cam_obj' = R · R_cam_obj,  t' = R · t
    depth:  z'(x') = z(x) · [R · K⁻¹ · x]_z = z(x) / [Rᵀ · K_out⁻¹ · x']_z

Rotating about the object's viewing ray d keeps t (t lies on d): the paper's in-plane
augmentation, done exactly at any image position (a 2-D rotation is exact only at the principal
point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np

from enroll.geometry import rot_axis

Rect = Tuple[int, int, int, int]  # (x0, y0, x1, y1): pixels x0 <= u < x1, y0 <= v < y1


def project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """(N, 2) pixels (u, v) of (N, 3) camera-frame points (z > 0)."""
    p = np.asarray(p_cam, np.float64).reshape(-1, 3) @ np.asarray(K, np.float64).T
    return p[:, :2] / p[:, 2:3]


def viewing_ray(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(3,) unit direction, camera frame, of the ray through pixel `uv` (2,)."""
    d = np.linalg.solve(np.asarray(K, np.float64), np.array([uv[0], uv[1], 1.0]))
    return d / np.linalg.norm(d)


def ray_rotation(t_cam_obj: np.ndarray, phi: float) -> np.ndarray:
    """(3, 3) rotation of the camera frame by `phi` about the ray through the point t (3,)."""
    return rot_axis(np.asarray(t_cam_obj, np.float64), phi)


def homography(K_src: np.ndarray, R: np.ndarray, K_out: np.ndarray) -> np.ndarray:
    """(3, 3) H = K_out · R · K_src⁻¹ taking source pixels to output pixels."""
    return np.asarray(K_out, np.float64) @ R @ np.linalg.inv(np.asarray(K_src, np.float64))


def _plane(r: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) float32 r · [u, v, 1] at every pixel: one row and one column, broadcast."""
    u = np.arange(int(width), dtype=np.float32) * np.float32(r[0]) + np.float32(r[2])
    v = np.arange(int(height), dtype=np.float32)[:, None] * np.float32(r[1])
    return u + v


def depth_den(R: np.ndarray, K_out: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) float32 z/z' per output pixel: [Rᵀ · K_out⁻¹ · x']_z (a plane in x')."""
    a = np.linalg.inv(np.asarray(K_out, np.float64))  # K_out⁻¹ x' = a @ [u, v, 1]
    return _plane((np.asarray(R, np.float64).T @ a)[2], width, height)  # z row of Rᵀ K_out⁻¹


def depth_factor(R: np.ndarray, K_out: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) float32 z'/z per output pixel: 1 / [Rᵀ · K_out⁻¹ · x']_z (a plane in x')."""
    den = depth_den(R, K_out, width, height)
    return np.reciprocal(den, out=den)


def warp_rgbd(
    color: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    K_src: np.ndarray,
    R: np.ndarray,
    K_out: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp a view into the rotated camera with intrinsics K_out and size (width, height).

    color (H, W, 3) uint8 (bilinear), depth (H, W) uint16 (nearest, so no depth is invented
    between surfaces; values rescaled by `depth_factor`, 0 stays 0), mask (H, W) bool or uint8.
    Returns (color (h, w, 3) uint8, depth (h, w) uint16, alpha (h, w) uint8 0..255 bilinear
    coverage of the mask; alpha >= 128 is the warped mask). Outside the source: 0.
    """
    H = homography(K_src, R, K_out)
    size = (int(width), int(height))
    flags = cv2.WARP_INVERSE_MAP
    Hinv = np.linalg.inv(H)
    c = cv2.warpPerspective(color, Hinv, size, flags=cv2.INTER_LINEAR | flags)
    m8 = mask.astype(np.uint8) * 255 if mask.dtype == bool else mask
    a = cv2.warpPerspective(m8, Hinv, size, flags=cv2.INTER_LINEAR | flags)
    d = cv2.warpPerspective(depth, Hinv, size, flags=cv2.INTER_NEAREST | flags)
    z = d.astype(np.float32)
    z *= depth_factor(R, K_out, size[0], size[1])
    np.clip(z, 0.0, 65535.0, out=z)
    z += 0.5  # the cast truncates: round to nearest
    return c, z.astype(np.uint16), a


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """(3, 3) intrinsics of the window whose pixel (0, 0) is pixel (x0, y0) of K's image."""
    Kc = np.array(K, np.float64, copy=True)
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    return Kc


@dataclass(frozen=True)
class WarpSource:
    """A view made ready for many warps (build it once per view, `WarpSource.of`).

    Only the part of the view around its mask is kept: nothing outside the mask is ever pasted,
    and bilinear colour or nearest depth at a silhouette pixel reads at most a pixel beyond the
    mask. The kept window (small enough to stay in cache) starts at source pixel `origin`.

    rgba: (h, w, 4) uint8, colour with alpha = mask · 255 (one bilinear warp resamples both
    identically). depth: (h, w) uint16. origin: (x, y) of rgba[0, 0] in the view. box:
    (x0, y0, x1, y1) the mask's bounding box, view pixels (x0 = x1 for an empty mask).
    reach: (M, 2) float64 view points whose convex hull holds every mask pixel's square grown
    by a pixel (bilinear reach): the vertices of the hull of the mask's hull vertices moved
    ±1.5 pixels (an object rarely fills its box: the hull's image is a tighter window than the
    box's).
    """

    rgba: np.ndarray
    depth: np.ndarray
    origin: tuple[int, int]
    box: Rect
    reach: np.ndarray

    MARGIN = 2  # pixels kept around the mask's box (bilinear reach plus one)

    @classmethod
    def of(cls, color: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> WarpSource:
        """color (H, W, 3) uint8, depth (H, W) uint16, mask (H, W) bool."""
        m = np.asarray(mask, bool)
        rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
        if len(rows) == 0:
            return cls(
                np.zeros((1, 1, 4), np.uint8),
                np.zeros((1, 1), np.uint16),
                (0, 0),
                (0, 0, 0, 0),
                np.zeros((0, 2)),
            )
        box = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        H, W = m.shape
        x0, y0 = max(box[0] - cls.MARGIN, 0), max(box[1] - cls.MARGIN, 0)
        x1, y1 = min(box[2] + cls.MARGIN, W), min(box[3] + cls.MARGIN, H)
        rgba = np.empty((y1 - y0, x1 - x0, 4), np.uint8)
        rgba[..., :3] = color[y0:y1, x0:x1]
        rgba[..., 3] = m[y0:y1, x0:x1].view(np.uint8) * np.uint8(255)
        return cls(rgba, np.ascontiguousarray(depth[y0:y1, x0:x1]), (x0, y0), box, _reach(m, box))


def _reach(mask: np.ndarray, box: Rect) -> np.ndarray:
    """`WarpSource.reach` of a non-empty (H, W) bool mask with bounding box `box`."""
    x0, y0, x1, y1 = box
    sub = np.ascontiguousarray(mask[y0:y1, x0:x1]).view(np.uint8)
    # the outer contours hold every set pixel's centre; their hull is the mask's hull
    contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = cv2.convexHull(np.concatenate(contours).reshape(-1, 2)).reshape(-1, 2)
    c = hull.astype(np.float64) + (x0, y0)
    d = np.array([[-1.5, -1.5], [-1.5, 1.5], [1.5, -1.5], [1.5, 1.5]])
    grown = (c[:, None, :] + d[None]).reshape(-1, 2)
    # only the hull's vertices bound a window (a camera rotation maps hulls to hulls), about a
    # third of the points to map per sample; half pixels are exact in float32
    return cv2.convexHull(grown.astype(np.float32)).reshape(-1, 2).astype(np.float64)


def warped_reach(points: np.ndarray, H: np.ndarray, width: int, height: int, margin: int) -> Rect:
    """The output pixels (x0, y0, x1, y1), clipped to width x height, inside the image of the
    convex hull of source `points` (M, 2) under the homography H (source -> output), grown by
    `margin` (all in front, else the whole output; no points: an empty window).

    A camera rotation keeps straight lines straight: the hull's image is the hull of the
    points' images, whose box bounds it.
    """
    if len(points) == 0:
        return (0, 0, 0, 0)
    # homogeneous images in one OpenCV call, the rest on a few dozen plain floats: numpy's
    # reductions cost about 5 µs each, per sample
    p = cv2.transform(np.asarray(points, np.float64).reshape(-1, 1, 2), np.asarray(H, np.float64))
    xs, ys, ws = p.reshape(-1, 3).T.tolist()
    if min(ws) <= 1e-9:
        return (0, 0, int(width), int(height))
    us = [x / w for x, w in zip(xs, ws)]
    vs = [y / w for y, w in zip(ys, ws)]
    umin, vmin, umax, vmax = min(us), min(vs), max(us), max(vs)
    u0 = min(max(math.floor(umin) - margin, 0), width)
    v0 = min(max(math.floor(vmin) - margin, 0), height)
    u1 = min(max(math.ceil(umax) + 1 + margin, 0), width)
    v1 = min(max(math.ceil(vmax) + 1 + margin, 0), height)
    if u0 >= u1 or v0 >= v1:
        return (0, 0, 0, 0)
    return (int(u0), int(v0), int(u1), int(v1))


def warped_box(box: Rect, H: np.ndarray, width: int, height: int, margin: int) -> Rect:
    """The output pixels (x0, y0, x1, y1), clipped to width x height, that the source pixels of
    `box` can reach under the homography H (3, 3) (source -> output), grown by `margin`.

    The box is widened by a pixel first (bilinear sampling reaches one pixel beyond a source
    pixel). A camera rotation keeps straight lines straight, so the quadrilateral of the corners
    bounds the image of the box (the corners must lie in front: else the whole output).
    """
    x0, y0, x1, y1 = box
    if x0 >= x1 or y0 >= y1:
        return (0, 0, 0, 0)
    # pixel centres at integers: the box's pixels span [x0 - 0.5, x1 - 0.5]; one more for bilinear
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(H, np.float64).tolist()  # 4 points: plain floats
    us, vs = [], []
    for x in (x0 - 1.5, x1 + 0.5):
        for y in (y0 - 1.5, y1 + 0.5):
            w = g * x + h * y + i
            if w <= 1e-9:
                return (0, 0, int(width), int(height))
            us.append((a * x + b * y + c) / w)
            vs.append((d * x + e * y + f) / w)
    u0 = min(max(math.floor(min(us)) - margin, 0), width)
    v0 = min(max(math.floor(min(vs)) - margin, 0), height)
    u1 = min(max(math.ceil(max(us)) + 1 + margin, 0), width)
    v1 = min(max(math.ceil(max(vs)) + 1 + margin, 0), height)
    if u0 >= u1 or v0 >= v1:
        return (0, 0, 0, 0)
    return (int(u0), int(v0), int(u1), int(v1))


def inv_intrinsics(K: np.ndarray) -> np.ndarray:
    """(3, 3) K⁻¹ of pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]], in closed form
    (np.linalg.inv costs more than the rest of a small warp's set-up)."""
    (fx, s, cx), (_, fy, cy) = np.asarray(K, np.float64)[:2].tolist()
    return np.array(
        [[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], [0, 1 / fy, -cy / fy], [0, 0, 1]]
    )


def warp_window(
    src: WarpSource, K_src: np.ndarray, R: np.ndarray, K_out: np.ndarray, win: Rect
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`warp_rgbd` of a prepared source, only inside the window `win` (x0, y0, x1, y1) of the
    output image with intrinsics K_out: the same pixels, computed for the window alone.

    Returns (color (h, w, 3) uint8, depth (h, w) uint16, alpha (h, w) uint8), h = y1 - y0,
    w = x1 - x0.
    """
    x0, y0, x1, y1 = win
    w, h = x1 - x0, y1 - y0
    Kw_inv = inv_intrinsics(crop_intrinsics(K_out, x0, y0))
    RT_Kw_inv = np.asarray(R, np.float64).T @ Kw_inv
    # output -> source pixels: H⁻¹ = K_src · Rᵀ · K_w⁻¹ (K_src of the kept part of the view)
    Hinv = crop_intrinsics(K_src, *src.origin) @ RT_Kw_inv
    flags = cv2.WARP_INVERSE_MAP
    c4 = cv2.warpPerspective(src.rgba, Hinv, (w, h), flags=cv2.INTER_LINEAR | flags)
    d = cv2.warpPerspective(src.depth, Hinv, (w, h), flags=cv2.INTER_NEAREST | flags)
    # z' = z / [Rᵀ K_w⁻¹ x']_z, rounded to nearest and saturated in one pass (0 stays 0)
    z = cv2.divide(d, _plane(RT_Kw_inv[2], w, h), dtype=cv2.CV_16U)
    # OpenCV's channel split: numpy's strided copies of c4[..., :3] cost about 50 times more
    return cv2.cvtColor(c4, cv2.COLOR_RGBA2RGB), z, cv2.extractChannel(c4, 3)
