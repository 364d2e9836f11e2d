"""One pose sample: a source view rotated about the object's viewing ray, pasted onto a
background, occluded, cropped and encoded, with its exact labels.

Steps (all in the crop, so each image is resampled once):
 1. R = rotation by φ about the ray through the object origin t (`inplane.ray_rotation`);
    R_cam_obj' = R · R_cam_obj, t' = t.
 2. The crop window: S × S centred on the origin's pixel p plus a jitter; K_crop.
 3. The view's colour, depth and mask warped by H = K_crop · R · K⁻¹ (`inplane.warp_window`),
    only over the part of the crop the object can reach (the rest is background).
 4. Pasted onto a background window (hard or feathered edge), occluders pasted over it
    (`occlusion`), occlusion ≤ max_occlusion measured against the full silhouette.
 5. Red encoding outside the visible mask; xy and the symmetry-canonical quaternion.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from enroll.errors import InvalidInputError
from enroll.synth.blend import blend_cutout, copy_masked, pad_for
from enroll.synth.crop import crop_origin, red_encode, xy_target
from enroll.synth.inplane import (
    WarpSource,
    crop_intrinsics,
    inv_intrinsics,
    project,
    ray_rotation,
    warp_window,
    warped_reach,
)
from enroll.synth.labels import Symmetry, canonical_quat
from enroll.synth.occlusion import Patch, paste, place_occluders

Blend = Literal["none", "feather"]


@dataclass(frozen=True)
class PoseConfig:
    """How pose samples are made.

    crop: S, the square crop's side in pixels. jitter_px: the crop centre is moved by up to this
    many pixels (uniform, each axis) off the object origin's pixel. max_occlusion: at most this
    fraction of the silhouette covered by occluders. max_occluders: per sample, 0..this many.
    red_beta / red_color: the focus encoding (0 = none, 1 = solid colour outside the mask).
    blend: the object's pasted edge, hard ("none") or feathered over `feather_px` (sigma).
    """

    crop: int = 320
    jitter_px: float = 8.0
    max_occlusion: float = 0.5
    max_occluders: int = 2
    red_beta: float = 0.6
    red_color: tuple[int, int, int] = (255, 0, 0)
    blend: Blend = "feather"
    feather_px: float = 1.0

    def __post_init__(self) -> None:
        if self.crop < 16:
            raise InvalidInputError(f"--crop {self.crop} is too small (at least 16 pixels)")
        if not 0.0 <= self.max_occlusion < 1.0:
            raise InvalidInputError("--max-occlusion must be in [0, 1)")
        if not 0.0 <= self.red_beta <= 1.0:
            raise InvalidInputError("--red-beta must be in [0, 1]")
        if self.jitter_px < 0 or self.jitter_px > self.crop / 4:
            raise InvalidInputError(f"--jitter must be in [0, crop/4 = {self.crop / 4:g}] pixels")
        if self.blend not in ("none", "feather"):
            raise InvalidInputError("--blend must be none or feather")


@dataclass(frozen=True)
class PoseSample:
    """Arrays of one sample (S = crop): rgb (S, S, 3) uint8 encoded, mask (S, S) uint8 (1 =
    visible object), depth (S, S) uint16, xy (2,), quat (4,) wxyz, R (3, 3), t (3,), K (3, 3)
    float32, occlusion float."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    xy: np.ndarray
    quat: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    occlusion: float


def background_window(
    color: np.ndarray,
    depth: np.ndarray | None,
    S: int,
    rng: np.random.Generator,
    depth_copy: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """A random (S, S) window of a background: (rgb uint8, depth uint16, 0 = none); depth must
    already be in the sample's depth unit (`scene_depth_in`). depth_copy=False gives the depth
    as a view of the scene's, to be only read (`compose_pose(out=...)` copies it once)."""
    h, w = color.shape[:2]
    x0, y0 = int(rng.integers(0, w - S + 1)), int(rng.integers(0, h - S + 1))
    rgb = color[y0 : y0 + S, x0 : x0 + S].copy()
    if depth is None:
        return rgb, np.zeros((S, S), np.uint16)
    d = depth[y0 : y0 + S, x0 : x0 + S]
    return rgb, d.copy() if depth_copy else d


def scene_depth_in(depth: np.ndarray | None, scale: float, depth_scale: float) -> np.ndarray | None:
    """A scene's depth (`scale` m per unit) in units of `depth_scale` m, uint16."""
    if depth is None or scale == depth_scale:
        return depth
    z = depth.astype(np.float64) * (scale / depth_scale) + 0.5
    return np.clip(z, 0, 65535).astype(np.uint16)


def nearest_depth(depth: np.ndarray, mask: np.ndarray) -> float | None:
    """The least nonzero value of the (h, w) uint16 `depth` where the (h, w) bool `mask` is
    set, or None if there is none (0 = no depth)."""
    # 0 - 1 wraps to 65535, so one masked minimum of depth - 1 skips the zeros (numpy's
    # masked selection and its nonzero test cost three passes more)
    low, _, at, _ = cv2.minMaxLoc(depth - np.uint16(1), mask.view(np.uint8))
    return None if at[0] < 0 or low >= 65535.0 else low + 1.0  # at (-1, -1): an empty mask


def compose_pose(
    src: WarpSource,
    K: np.ndarray,
    depth_scale: float,
    T_cam_obj: np.ndarray,
    phi: float,
    bg_rgb: np.ndarray,
    bg_depth: np.ndarray,
    occluders: list[Patch],
    sym: Symmetry,
    config: PoseConfig,
    rng: np.random.Generator,
    out: Mapping[str, np.ndarray] | None = None,
) -> PoseSample:
    """The sample for one source view (`WarpSource.of(color, depth, mask)` of its colour, depth
    in `depth_scale` m and mask; K (3, 3), T_cam_obj (4, 4)) rotated by `phi` about the
    object's viewing ray, on the background window bg_rgb (S, S, 3) uint8 / bg_depth (S, S)
    uint16 in the same depth unit. Occluder patches' depth is in that unit too.

    bg_rgb and bg_depth are painted over and become the sample's rgb (before the encoding) and
    depth: pass copies (`background_window` makes them). out: arrays "rgb" (S, S, 3) uint8,
    "mask" (S, S) uint8 and "depth" (S, S) uint16 to write the sample's images into (a
    `ShardWriter.slot()`: the sample is composed in the writer's batch); bg_depth is then only
    read (a view of the scene will do).

    Only the window of the crop that the object's silhouette can reach is warped and blended
    (`inplane.warped_reach`, a pixel more; the feather's blur sees the zeros beyond it,
    `blend.pad_for`); outside it a sample is its background and occluders, as a whole-crop
    warp would make it (nothing of the source shows outside its mask).
    """
    S = config.crop
    t = T_cam_obj[:3, 3]
    R = ray_rotation(t, phi)
    R_obj = R @ T_cam_obj[:3, :3]
    t_obj = R @ t  # = t up to rounding: t lies on the rotation axis
    p = project(K, t_obj)[0]
    x0, y0 = crop_origin(p, rng.uniform(-config.jitter_px, config.jitter_px, 2), S)
    Kc = crop_intrinsics(K, x0, y0)
    win = warped_reach(src.reach, Kc @ R @ inv_intrinsics(K), S, S, 1)  # H = K_c R K⁻¹
    wx0, wy0, wx1, wy1 = win
    rgb, out_d = bg_rgb, bg_depth
    if out is not None:
        out_d = out["depth"]
        np.copyto(out_d, bg_depth)
    if wx0 < wx1:
        c, d, a = warp_window(src, K, R, Kc, win)
        sil_w = a >= 128
        under = rgb[wy0:wy1, wx0:wx1]
        pad = pad_for(win, S, S, config.feather_px) if config.blend == "feather" else (0,) * 4
        blend_cutout(c, sil_w, under, config.blend, config.feather_px, out=under, pad=pad)
        copy_masked(d, sil_w, out_d[wy0:wy1, wx0:wx1])
    else:  # the object is wholly outside the crop
        sil_w = np.zeros((0, 0), bool)
        d = np.zeros((0, 0), np.uint16)
    # occluders over it
    placements, cover = place_occluders(
        sil_w, occluders, rng, config.max_occlusion, config.max_occluders, origin=(wx0, wy0)
    )
    if placements:
        near = nearest_depth(d, sil_w)
        if near is None:  # no depth on the silhouette: the origin's
            near = float(t_obj[2]) / depth_scale
        for pl in placements:
            paste(rgb, out_d, occluders[pl.patch], pl.x, pl.y, near, 0.01 / depth_scale)
        vis_w = sil_w & ~cover
    else:
        vis_w = sil_w
    n_sil = int(np.count_nonzero(sil_w))
    occl = 0.0 if n_sil == 0 else 1.0 - np.count_nonzero(vis_w) / n_sil
    if out is None:
        visible = np.zeros((S, S), np.uint8)
    else:
        visible = out["mask"]
        visible.fill(0)
    visible[wy0:wy1, wx0:wx1] = vis_w
    enc = red_encode(
        rgb, visible, config.red_beta, config.red_color, win, None if out is None else out["rgb"]
    )
    p_crop = project(Kc, t_obj)[0]
    return PoseSample(
        rgb=enc,
        mask=visible,
        depth=out_d,
        xy=xy_target(p_crop, S),
        quat=canonical_quat(R_obj, sym).astype(np.float32),
        R=R_obj.astype(np.float32),
        t=t_obj.astype(np.float32),
        K=Kc.astype(np.float32),
        occlusion=float(occl),
    )
