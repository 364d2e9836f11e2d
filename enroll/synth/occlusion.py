"""Occluders: cut-outs of other objects (or clutter from the scenes) pasted over the object.

The occluded fraction is measured per pixel against the object's full silhouette in the crop:
occlusion = |silhouette ∧ occluders| / |silhouette| = 1 − visible / full.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from enroll.synth.blend import copy_masked


@dataclass(frozen=True)
class Patch:
    """A cut-out: rgb (h, w, 3) uint8, mask (h, w) bool, depth (h, w) float32 (0 = none), in
    the depth unit of the images it is pasted into."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


def cut_out(
    rgb: np.ndarray, mask: np.ndarray, depth: np.ndarray | None, max_side: int
) -> Patch | None:
    """The bounding box of `mask` as a Patch, scaled down to at most `max_side` pixels."""
    ys, xs = np.nonzero(mask)
    if len(xs) < 16:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    c, m = rgb[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    d = np.zeros(m.shape, np.float32) if depth is None else depth[y0:y1, x0:x1].astype(np.float32)
    s = max_side / max(m.shape)
    if s < 1.0:
        size = (max(1, int(m.shape[1] * s)), max(1, int(m.shape[0] * s)))
        c = cv2.resize(c, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        d = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
    return Patch(np.ascontiguousarray(c), np.ascontiguousarray(m), np.ascontiguousarray(d))


def scene_patches(
    rgb: np.ndarray, instance: np.ndarray, depth: np.ndarray | None, max_side: int
) -> list[Patch]:
    """One Patch per instance id > 0 of a scene's instance map."""
    out = []
    ids = np.flatnonzero(np.bincount(instance.ravel())) if instance.size else []
    for i in ids:  # np.unique's order, without its sort of every pixel
        if i == 0:
            continue
        m = instance == i
        # cut_out of the instance's bounding box: its pixels, not the whole scene's, scanned
        x, y, w, h = cv2.boundingRect(m.view(np.uint8))
        box = (slice(y, y + h), slice(x, x + w))
        p = cut_out(rgb[box], m[box], None if depth is None else depth[box], max_side)
        if p is not None:
            out.append(p)
    return out


@dataclass(frozen=True)
class Placement:
    patch: int
    x: int
    y: int


def place_occluders(
    silhouette: np.ndarray,
    patches: Sequence[Patch],
    rng: np.random.Generator,
    max_occlusion: float,
    max_count: int = 2,
    tries: int = 8,
    origin: tuple[int, int] = (0, 0),
) -> tuple[list[Placement], np.ndarray]:
    """Choose up to `max_count` occluders over the (h, w) bool silhouette, keeping the
    occluded fraction at most `max_occlusion`. Returns (placements, (h, w) bool cover).

    The silhouette may be a window of the image whose pixel (0, 0) is the image's pixel
    `origin` (x, y), holding every silhouette pixel: placements are then in image pixels, the
    cover in the window's (an occluder matters only where it covers the object).
    """
    cover = np.zeros_like(silhouette)
    n_sil = int(np.count_nonzero(silhouette))
    if not patches or n_sil == 0 or max_occlusion <= 0:
        return [], cover
    count = int(rng.integers(0, max_count + 1))
    if count == 0:
        return [], cover
    pick = _PixelPicker(silhouette)
    ox, oy = origin
    limit = max_occlusion * n_sil
    covered = 0
    out = []
    for _ in range(count):
        for _ in range(tries):
            k = int(rng.integers(len(patches)))
            p = patches[k]
            h, w = p.mask.shape
            j = int(rng.integers(n_sil))  # an occluder edge lands somewhere on the object
            py, px = pick(j)
            x = int(px - rng.integers(0, w)) if rng.random() < 0.5 else px
            y = int(py - rng.integers(0, h)) if rng.random() < 0.5 else py
            # only the pixels this patch adds to the cover can raise the occluded count
            s = _slices(cover.shape, x, y, h, w)
            if s is None:
                gained, new = 0, None
            else:
                new = np.greater(p.mask[s[1]], cover[s[0]])  # mask & ~cover in one pass
                gained = int(np.count_nonzero(new & silhouette[s[0]]))
            if covered + gained <= limit:
                if new is not None:
                    cover[s[0]] |= new
                covered += gained
                out.append(Placement(k, x + ox, y + oy))
                break
    return out, cover


class _PixelPicker:
    """(y, x) of the j-th set pixel of a bool image in row-major order, as np.nonzero would
    give it, without listing every pixel (a row count, then one row)."""

    def __init__(self, image: np.ndarray) -> None:
        self.image = image
        # OpenCV's row sums: np.count_nonzero(axis=1) costs three times more
        u8 = np.ascontiguousarray(image).view(np.uint8)
        rows = cv2.reduce(u8, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)
        self.ends = np.cumsum(rows.ravel())

    def __call__(self, j: int) -> tuple[int, int]:
        y = int(np.searchsorted(self.ends, j, side="right"))
        before = int(self.ends[y - 1]) if y else 0
        return y, int(np.flatnonzero(self.image[y])[j - before])


def _slices(shape: tuple[int, ...], x: int, y: int, h: int, w: int):
    """(destination, source) slices of an (h, w) patch at (x, y) in an image of `shape`."""
    xa, ya, xb, yb = max(x, 0), max(y, 0), min(x + w, shape[1]), min(y + h, shape[0])
    if xa >= xb or ya >= yb:
        return None
    return (slice(ya, yb), slice(xa, xb)), (slice(ya - y, yb - y), slice(xa - x, xb - x))


def paste(
    rgb: np.ndarray, depth: np.ndarray, patch: Patch, x: int, y: int, front: float, gap: float
) -> None:
    """Paste `patch` into rgb (S, S, 3) uint8 and depth (S, S) (any unit) at (x, y), in place.

    A cut-out from elsewhere has no true depth here; it is moved to lie wholly in front of
    `front` (the object's nearest depth) by at least `gap`, keeping its own relief: its
    farthest pixel goes to front - gap, so wherever it covers the object it is nearer than the
    object. A relief deeper than that is cut at one depth unit (a depth of 0 would read as
    none, and a negative one would wrap round to far behind). patch.depth must be in the unit
    of `depth`.
    """
    s = _slices(rgb.shape, x, y, *patch.mask.shape)
    if s is None:
        return
    dst, src = s
    m = patch.mask[src]
    copy_masked(patch.rgb[src], m, rgb[dst])
    d = patch.depth[src]
    valid = m & (d > 0)
    region = depth[dst]
    if cv2.countNonZero(valid.view(np.uint8)):
        shift = min(0.0, front - gap - cv2.minMaxLoc(d, valid.view(np.uint8))[1])
        # one masked copy: the shifted depth where the patch has depth, 0 where it has none
        np.copyto(region, np.maximum(d + shift, 1.0) * valid, where=m, casting="unsafe")
    else:
        np.copyto(region, 0, where=m)
