"""Segmentation scenes: several objects' cut-outs pasted onto a full background scene, each moved
there exactly (a rotation of the camera about its centre, `placement`), with a per-pixel class
map, an instance map, depth, and every pasted object's 6-D pose, full silhouette and visible
fraction.

The scene's own labels stay where nothing is pasted over them (the paper: "we overlay the
turntable images onto it, occluding the already existing objects, and concurrently generate
pixel-wise ground truth annotation").

Among the pasted objects the nearer surface wins, pixel by pixel (a depth test on their warped
depth), in rgb, label, instance, depth and the visible fractions alike, so an object is shown
covering another only where it lies in front of it. A depth test rather than pasting in order
of distance: objects of different sizes at random places overlap in any order, and one placed
across another's hollow (a mug's handle) is in front of it in some pixels and behind in others.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from enroll.errors import InvalidInputError
from enroll.synth.blend import blend_cutout
from enroll.synth.inplane import crop_intrinsics, homography, project, warp_rgbd, warped_box
from enroll.synth.placement import move_to_ray


@dataclass(frozen=True)
class SceneConfig:
    """objects: (min, max) pasted per scene; max_objects: the per-scene object arrays' length
    (at least objects[1]); margin_px: the origin lands at least this far inside the image;
    blend / feather_px: as for pose samples.

    contact / place_tries: solid objects do not pass through one another, so a placement
    where more than 0.5 % of the object's silhouette lies over an earlier pasted object with
    the two surfaces nearer each other than `contact` times their distance (3 %: 16 mm at
    0.55 m) is drawn again, up to place_tries placements in all (the one touching least is
    kept). Depth-based visibility (bop_toolkit's, with its 15 mm tolerance) cannot tell such
    surfaces apart, and would call both visible."""

    objects: tuple[int, int] = (1, 4)
    margin_px: int = 40
    blend: str = "feather"
    feather_px: float = 1.0
    contact: float = 0.03
    place_tries: int = 6

    def __post_init__(self) -> None:
        lo, hi = self.objects
        if not 1 <= lo <= hi <= 16:
            raise InvalidInputError("objects per scene must satisfy 1 <= min <= max <= 16")
        if not 0.0 <= self.contact < 1.0 or self.place_tries < 1:
            raise InvalidInputError("scene contact must be in [0, 1) and place_tries >= 1")

    @property
    def max_objects(self) -> int:
        return self.objects[1]


@dataclass(frozen=True)
class Pasted:
    """One source view to paste: its images, intrinsics K (3, 3), T_cam_obj (4, 4), class."""

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray
    class_id: int


def compose_scene(
    bg_rgb: np.ndarray,
    bg_depth: np.ndarray | None,
    bg_label: np.ndarray | None,
    bg_instance: np.ndarray | None,
    K: np.ndarray,
    items: list[Pasted],
    config: SceneConfig,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """One scene (H, W from bg_rgb): the row of a /seg shard (see datasets/README.md).

    bg_depth in the sources' depth unit (uint16) or None; bg_label (H, W) uint16 already in the
    shard's class ids; bg_instance (H, W) uint16 (its ids are offset by max_objects here).
    Pasted objects get instance ids 1..k in pasting order; each covers the scene, and covers an
    earlier pasted object where its depth (`_test_depth`) is smaller.
    """
    H, W = bg_rgb.shape[:2]
    P = config.max_objects
    rgb = bg_rgb.copy()
    depth = np.zeros((H, W), np.uint16) if bg_depth is None else bg_depth.copy()
    label = np.zeros((H, W), np.uint16) if bg_label is None else bg_label.astype(np.uint16)
    instance = np.zeros((H, W), np.uint16)
    if bg_instance is not None:
        instance[bg_instance > 0] = bg_instance[bg_instance > 0] + P
    cls = np.zeros(P, np.int32)
    R_out = np.zeros((P, 3, 3), np.float32)
    t_out = np.zeros((P, 3), np.float32)
    full = np.zeros(P, np.int64)
    px_all = np.zeros(P, np.int32)
    bbox_all = np.full((P, 4), -1, np.int32)
    silhouettes = np.zeros((P, H, W), np.uint8)
    Kinv = np.linalg.inv(K)
    # the pasted objects' depth test values; _FAR where none is (the scene is always covered)
    zbuf = np.full((H, W), _FAR, np.uint16)
    m = config.margin_px
    for j, it in enumerate(items[:P]):
        t = it.T_cam_obj[:3, 3]
        best = None
        for _ in range(config.place_tries):
            uv = rng.uniform([m, m], [max(m + 1, W - m), max(m + 1, H - m)])
            target = Kinv @ np.array([uv[0], uv[1], 1.0])
            R_try = move_to_ray(t, target, rng.uniform(-np.pi, np.pi))
            warped = warp_rgbd(it.color, it.depth, it.mask, it.K, R_try, K, W, H)
            sil_try = warped[2] >= 128
            box, z = _test_depth_box(warped[1], sil_try)
            touching = _touching(zbuf, box, z, config.contact)
            if best is None or touching < best[0]:
                best = (touching, R_try, warped, sil_try, box, z)
            if touching <= 0.005 * np.count_nonzero(sil_try):
                break
        _, R, (c, d, a), sil, box, z = best
        s8 = sil.view(np.uint8)
        win = _nearer(zbuf, box, z, sil)
        rgb = blend_cutout(c, win, rgb, config.blend, config.feather_px)
        cv2.copyTo(d, win.view(np.uint8), depth)
        label[win] = it.class_id
        instance[win] = j + 1
        cls[j] = it.class_id
        R_out[j] = R @ it.T_cam_obj[:3, :3]
        t_out[j] = R @ t
        full[j] = int(np.count_nonzero(sil))
        silhouettes[j] = s8
        px_all[j], bbox_all[j] = whole_silhouette(it.mask, it.K, R, K, sil)
    n = min(len(items), P)
    visible = np.zeros(P, np.float32)
    counts = np.bincount(instance.ravel(), minlength=P + 1)
    for j in range(n):
        visible[j] = counts[j + 1] / full[j] if full[j] else 0.0
    inst_ids = np.where(np.arange(P) < n, np.arange(1, P + 1), 0).astype(np.int32)
    return {
        "rgb": rgb,
        "label": label,
        "instance": instance,
        "depth": depth,
        "K": K.astype(np.float32),
        "obj_count": n,
        "obj_class": cls,
        "obj_instance": inst_ids,
        "obj_R": R_out,
        "obj_t": t_out,
        "obj_visible": visible,
        "obj_mask": silhouettes,
        "obj_px_all": px_all,
        "obj_bbox": bbox_all,
    }


def whole_silhouette(
    mask: np.ndarray, K_src: np.ndarray, R: np.ndarray, K: np.ndarray, sil: np.ndarray
) -> tuple[int, list[int]]:
    """The pasted view's whole silhouette, as bop_toolkit's calc_gt_info renders it on a
    canvas three times the image (the image in its middle): (pixel count, [x, y, w, h] box in
    image pixels, w = max - min as its `misc.calc_2d_bbox`; [-1] * 4 when empty), counting the
    part of a truncated object outside the image and not clipping its box.

    mask (h, w) the source view's mask (K_src), R the camera rotation it is pasted with, K and
    sil (H, W) bool the scene's intrinsics and the silhouette in the image (the image part is
    taken from sil, so the two agree there). Only the canvas window the source mask's box can
    reach is warped, and only when that window leaves the image.
    """
    H, W = sil.shape
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    K3 = crop_intrinsics(K, -W, -H)  # the canvas: the image at (W, H)
    H3 = homography(K_src, R, K3)
    wx0, wy0, wx1, wy1 = warped_box((x, y, x + w, y + h), H3, 3 * W, 3 * H, 1)
    ys, xs = [], []
    n = int(np.count_nonzero(sil))
    if n:
        cols = np.flatnonzero(sil.any(0))
        rows = np.flatnonzero(sil.any(1))
        xs += [int(cols[0]), int(cols[-1])]
        ys += [int(rows[0]), int(rows[-1])]
    if wx0 < W or wy0 < H or wx1 > 2 * W or wy1 > 2 * H:
        m8 = mask.astype(np.uint8) * 255 if mask.dtype == bool else mask
        Hw = homography(K_src, R, crop_intrinsics(K3, wx0, wy0))
        size = (wx1 - wx0, wy1 - wy0)
        a = cv2.warpPerspective(
            m8, np.linalg.inv(Hw), size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        )
        out = a >= 128
        # the image's part is sil's
        ia, ib = max(W - wx0, 0), min(2 * W - wx0, size[0])
        ja, jb = max(H - wy0, 0), min(2 * H - wy0, size[1])
        if ia < ib and ja < jb:
            out[ja:jb, ia:ib] = False
        n += int(np.count_nonzero(out))
        if out.any():
            cols = np.flatnonzero(out.any(0)) + wx0 - W
            rows = np.flatnonzero(out.any(1)) + wy0 - H
            xs += [int(cols[0]), int(cols[-1])]
            ys += [int(rows[0]), int(rows[-1])]
    if not n:
        return 0, [-1, -1, -1, -1]
    return n, [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)]


_FAR = np.uint16(65535)


def _test_depth(d: np.ndarray, sil: np.ndarray) -> np.ndarray:
    """(h, w) uint16: the warped depth d (h, w) of one pasted object on its silhouette sil
    (h, w) bool, its holes (0: the sensor saw nothing there) filled with the depth of the
    nearest silhouette pixel that has one (OpenCV's distance transform with pixel labels), and
    _FAR off the silhouette. An object with no depth at all is _FAR throughout: it covers the
    scene, and lies behind every other pasted object."""
    z = np.where(sil, d, 0).astype(np.uint16)
    valid = z > 0
    n = cv2.countNonZero(valid.view(np.uint8))
    if n == 0:
        return np.full(d.shape, _FAR, np.uint16)
    holes = sil & ~valid
    if cv2.countNonZero(holes.view(np.uint8)):
        # the zero pixels of `src` are the ones with depth; each pixel gets the label (1..n,
        # row-major) of the nearest of them
        src = (~valid).view(np.uint8)
        _, lab = cv2.distanceTransformWithLabels(
            src, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
        )
        values = z[valid]  # row-major, as the labels count
        z[holes] = values[lab[holes] - 1]
    z[~sil] = _FAR
    return z


def _test_depth_box(d: np.ndarray, sil: np.ndarray):
    """(box, z): the bounding box (two slices, or None when sil (H, W) is empty) of the
    silhouette and the object's `_test_depth` there from its warped depth d (H, W)."""
    x, y, w, h = cv2.boundingRect(sil.view(np.uint8))
    if w == 0 or h == 0:
        return None, None
    box = (slice(y, y + h), slice(x, x + w))
    return box, _test_depth(d[box], sil[box])


def _touching(zbuf: np.ndarray, box, z: np.ndarray | None, contact: float) -> int:
    """Pixels where the object (test depth z over box) and an earlier pasted one (zbuf) are
    both present with depths within `contact` times the nearer one's."""
    if box is None:
        return 0
    zb = zbuf[box]
    both = (z != _FAR) & (zb != _FAR)
    if not cv2.countNonZero(both.view(np.uint8)):
        return 0
    a, b = z[both].astype(np.float32), zb[both].astype(np.float32)
    return int(np.count_nonzero(np.abs(a - b) < np.float32(contact) * np.minimum(a, b)))


def _nearer(zbuf: np.ndarray, box, z: np.ndarray | None, sil: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the silhouette sil (H, W) bool where the object (test depth
    z over box, `_test_depth_box`) lies in front of what was pasted before (zbuf (H, W)
    uint16, updated there)."""
    win = np.zeros_like(sil)
    if box is None:
        return win
    zb = zbuf[box]
    # ties (two objects with no depth) go to the later one, as pasting over would
    front = sil[box] & (z <= zb)
    win[box] = front
    np.copyto(zb, z, where=front)
    return win


def origin_pixels(K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of the pasted objects' origins t (N, 3): where a detector should find them."""
    return project(K, t)
