"""What the views say about a hypothesis: project one sequence's cloud, moved into another
sequence's plate frame, into that sequence's views and compare with its masks and depth.

A right alignment puts every point where the other sequence's cameras either saw it (on the
measured surface: `agree`) or could not see it (behind the measured surface: `hidden`, which is
how a sequence fills another's unseen bottom); never outside the masks, in front of the measured
depth, or under the plate (`violate`). Overlap fitness alone cannot tell a flip that lays one
half-shell onto the other from the truth; `hidden` can: the truth closes the model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from enroll.align.views import ViewData
from enroll.geometry import transform_points


@dataclass(frozen=True)
class EvidenceConfig:
    """surface_tol_m: |point depth - measured depth| counted as on the surface.
    free_tol_m: a point this far in front of the measured surface is in seen-empty space.
    plate_tol_m: a point this far under the plate is inside it. mask_margin_px: pixels of
    slack around the mask (in the reduced image) before a point counts as outside it.
    depth_margin_px: a point is in seen-empty space only when every depth measured within
    this many pixels (of the reduced image) lies behind it: a thin part is a pixel or two
    wide, and a point on it projected a pixel off (rounding, calibration, the depth's own
    registration) lands on the background behind it.
    depth_only: only seen-through space contradicts a point, not the mask alone (off by
    default: a point outside the masks of most views that see its pixel is refuted; thin
    objects lying flat rise less above the plate than free_tol_m, so depth alone let a thin
    plate turned over and shifted by centimetres pass).
    violate_frac: a point is a violator when this share of the views that see its pixel
    contradict it (noise, flying pixels and mask errors spoil a few views, not most)."""

    surface_tol_m: float = 0.004
    free_tol_m: float = 0.006
    plate_tol_m: float = 0.004
    mask_margin_px: int = 2
    depth_margin_px: int = 1
    violate_frac: float = 0.3
    depth_only: bool = False


@dataclass(frozen=True)
class Evidence:
    """Shares of the moved points (each in [0, 1]; they sum to 1)."""

    agree: float  # on a surface some view measured
    hidden: float  # never on a measured surface, never contradicted: fills unseen sides
    violate: float  # outside a mask, in front of measured depth, or under the plate
    n: int


class ViewStack:
    """One sequence's views stacked for fast projection: K (3, 3), T_cam_plate (V, 4, 4),
    masks dilated by the margin (V, h, w) bool, depth (V, h, w) float32 metres, depth_near
    (V, h, w): the nearest depth within the depth margin (0 = none)."""

    def __init__(self, views: tuple[ViewData, ...], config: EvidenceConfig) -> None:
        self.K = views[0].K
        self.T = np.stack([v.T_cam_plate for v in views])
        k = 2 * config.mask_margin_px + 1
        kernel = np.ones((k, k), np.uint8)
        self.mask = np.stack([cv2.dilate(v.mask.astype(np.uint8), kernel) > 0 for v in views])
        self.depth = np.stack([v.depth_m for v in views])
        # the nearest surface measured around each pixel (no depth = infinitely far)
        kd = 2 * config.depth_margin_px + 1
        far = np.where(self.depth > 0, self.depth, np.float32(np.inf))
        near = np.stack([cv2.erode(f, np.ones((kd, kd), np.uint8)) for f in far])
        self.depth_near = np.where(np.isfinite(near), near, np.float32(0)).astype(np.float32)
        self.h, self.w = self.mask.shape[1:]
        # projection rows K · T_cam_plate[:3] per view, and the images flattened for look-ups
        self.P = np.matmul(self.K[None], self.T[:, :3, :])
        self.view_offset = (np.arange(len(self.T)) * (self.h * self.w))[:, None]
        self.mask_flat = self.mask.ravel()
        self.depth_flat = self.depth.ravel()
        self.near_flat = self.depth_near.ravel()


def _project(
    points_plate: np.ndarray, stack: ViewStack
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside (V, N) bool: the point projects into view v's image in front of its camera,
    flat (V, N): its pixel's index into the stacked images (0 where not inside), z (V, N):
    its depth in each camera) of (N, 3) points in the stack's plate frame."""
    P = stack.P  # (V, 3, 4): pixel rows times depth, then depth
    pc = np.matmul(P[:, :, :3], points_plate.T) + P[:, :, 3:]  # (V, 3, N)
    z = pc[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.rint(pc[:, 0] / zs)
    v = np.rint(pc[:, 1] / zs)
    inside = front & (u >= 0) & (u < stack.w) & (v >= 0) & (v < stack.h)
    # one flat index into the stacked images serves every look-up
    flat = np.where(inside, (stack.view_offset + v * stack.w + u), 0).astype(np.intp)
    return inside, flat, z


def _votes(
    points_plate: np.ndarray, stack: ViewStack, config: EvidenceConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point of (N, 3) points in the stack's plate frame, over the stack's views: (contra
    (N,) views contradicting it, seen (N,) views whose image it projects into, on_surface
    (N,) views that measured a surface at it)."""
    inside, flat, z = _project(points_plate, stack)
    in_mask = stack.mask_flat[flat] & inside
    d = stack.depth_flat[flat]
    has_d = in_mask & (d > 0)
    # Seen-through space: the camera measured something farther away along the point's ray
    # (nearest depth within the margin, so a thin part's point a pixel off is not refuted by
    # the background beside it); a pixel without depth says nothing, though its neighbours
    # have some. Outside the mask: refuted unless depth_only (masks may miss thin, dark or
    # shiny parts in some views; the vote over views absorbs a few such misses).
    d_near = stack.near_flat[flat]
    in_front = inside & (d > 0) & (z < d_near - config.free_tol_m)
    out_mask = np.zeros_like(in_front) if config.depth_only else inside & ~in_mask
    on_surface = has_d & (np.abs(z - d) <= config.surface_tol_m)
    return (out_mask | in_front).sum(0), inside.sum(0), on_surface.sum(0)


def evidence(
    points_plate: np.ndarray, stack: ViewStack, config: EvidenceConfig = EvidenceConfig()
) -> Evidence:
    """Classify (N, 3) points given in the plate frame of the sequence whose views `stack` holds."""
    return evidence_many(points_plate[None], stack, config)[0]


def evidence_many(
    points_plate: np.ndarray, stack: ViewStack, config: EvidenceConfig = EvidenceConfig()
) -> list[Evidence]:
    """`evidence` of K sets of points at once, (K, N, 3) in the stack's plate frame: one
    projection of all K·N points (the hypotheses a registration scores, the shifts a polish
    tries), which costs a quarter less than K calls."""
    k, n = points_plate.shape[:2]
    if n == 0:
        return [Evidence(0.0, 0.0, 1.0, 0)] * k
    contra, seen, on_surface = (
        x.reshape(k, n) for x in _votes(points_plate.reshape(-1, 3), stack, config)
    )
    under = points_plate[..., 2] < -config.plate_tol_m
    # every view saw the whole object: a point no view sees is not on it
    violate = under | (seen == 0) | (contra > config.violate_frac * np.maximum(seen, 1))
    agree = ~violate & (on_surface > 0)
    hidden = ~violate & ~agree
    g, h, v = agree.mean(1), hidden.mean(1), violate.mean(1)
    return [Evidence(float(g[i]), float(h[i]), float(v[i]), int(n)) for i in range(k)]


def refuted(
    points: Sequence[tuple[np.ndarray, ViewStack]], config: EvidenceConfig = EvidenceConfig()
) -> np.ndarray:
    """(N,) bool: where the views of several sequences say there is no surface. The same N
    points come in each sequence's plate frame with its stack, [(points (N, 3), stack), ...];
    a point is refuted when more than `violate_frac` of all the views whose image it falls in
    saw through it or saw it outside the object's mask (`evidence`'s vote, over every view).

    A pixel without depth (a shiny part, a hole in the scan) says nothing, and nor does one
    view alone: a point on a curved surface a pixel past its limb sees the background in a
    view or two of sixty, which is no proof of free space."""
    contra: np.ndarray | int = 0
    seen: np.ndarray | int = 0
    for p, stack in points:
        c, s, _ = _votes(p, stack, config)
        contra, seen = contra + c, seen + s
    return np.asarray(contra > config.violate_frac * np.maximum(seen, 1), bool)


def pair_evidence(
    Ts_b_a: np.ndarray,
    points_a: np.ndarray,
    stack_a: ViewStack,
    points_b: np.ndarray,
    stack_b: ViewStack,
    config: EvidenceConfig = EvidenceConfig(),
) -> list[tuple[Evidence, Evidence]]:
    """Per hypothesis of (K, 4, 4) Ts_b_a (a's plate frame in b's): (a's (N, 3) points in b's
    views, b's (M, 3) points in a's views)."""
    from enroll.geometry import inv_T

    e_ab = evidence_many(np.stack([transform_points(T, points_a) for T in Ts_b_a]), stack_b, config)
    e_ba = evidence_many(
        np.stack([transform_points(inv_T(T), points_b) for T in Ts_b_a]), stack_a, config
    )
    return list(zip(e_ab, e_ba))
