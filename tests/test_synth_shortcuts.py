"""The compositor's per-sample shortcuts compute what their plain definitions do: the focus
encoding's formula and its inverse, the reduced reach's window, the occluder paste's depth and
the nearest silhouette depth."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.synth.compositor import nearest_depth
from enroll.synth.crop import crop_origin, red_decode, red_encode, xy_target
from enroll.synth.inplane import WarpSource, warped_reach
from enroll.synth.occlusion import Patch, paste


@settings(max_examples=30, deadline=None)
@given(
    st.integers(0, 10_000),
    st.floats(0.0, 0.95),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
)
def test_red_encode_is_the_formula_rounded_and_decodes(seed: int, beta: float, color) -> None:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    mask = rng.random((40, 50)) < 0.3
    enc = red_encode(img, mask, beta, color)
    want = (1.0 - beta) * img.astype(np.float64) + beta * np.asarray(color, np.float64)
    out = ~mask
    assert np.abs(enc[out].astype(np.float64) - want[out]).max(initial=0) <= 0.5 + 1e-4
    assert np.array_equal(enc[mask], img[mask])  # inside the mask: untouched
    dec = red_decode(enc, mask, beta, color)
    assert np.array_equal(dec[mask], img[mask])
    err = np.abs(dec[out].astype(int) - img[out]).max(initial=0)
    assert err <= 0.5 / (1.0 - beta) + 1.0
    # into a given array, a box holding the mask: the same bytes
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows):
        box = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        into = np.empty_like(img)
        assert red_encode(img, mask, beta, color, box, into) is into
        assert np.array_equal(into, enc)


@settings(max_examples=60, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(-8, 8), st.floats(-8, 8))
def test_crop_origin_and_xy_are_their_numpy_formulas(px, py, jx, jy) -> None:
    S = 64
    c = np.array([px, py]) + np.array([jx, jy]) - (S - 1) / 2
    assert crop_origin(np.array([px, py]), np.array([jx, jy]), S) == tuple(np.rint(c).astype(int))
    want = ((np.array([px, py]) - (S - 1) / 2) / (S / 2)).astype(np.float32)
    assert np.array_equal(xy_target(np.array([px, py]), S), want)
    assert crop_origin(np.array([0.5 + (S - 1) / 2, 1.5 + (S - 1) / 2]), np.zeros(2), S) == (0, 2)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_reach_hull_gives_the_window_of_every_grown_vertex(seed: int) -> None:
    """`WarpSource.reach` keeps only the hull of the grown hull vertices: any homography maps
    them to the very window all four grown copies of every vertex give."""
    rng = np.random.default_rng(seed)
    mask = np.zeros((60, 80), bool)
    for _ in range(3):
        x, y = rng.integers(0, 70), rng.integers(0, 50)
        mask[y : y + rng.integers(1, 20), x : x + rng.integers(1, 30)] = True
    src = WarpSource.of(np.zeros((60, 80, 3), np.uint8), np.zeros((60, 80), np.uint16), mask)
    x0, y0, _, _ = src.box
    sub = np.ascontiguousarray(mask[src.box[1] : src.box[3], x0 : src.box[2]]).view(np.uint8)
    contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = cv2.convexHull(np.concatenate(contours).reshape(-1, 2)).reshape(-1, 2) + (x0, y0)
    d = np.array([[-1.5, -1.5], [-1.5, 1.5], [1.5, -1.5], [1.5, 1.5]])
    every = (hull[:, None, :] + d[None]).reshape(-1, 2)
    assert len(src.reach) <= len(every)
    for _ in range(5):
        scale = [[0.3, 0.3, 20], [0.3, 0.3, 20], [2e-3, 2e-3, 0.3]]
        H = np.eye(3) + rng.normal(0, 1, (3, 3)) * scale
        m = int(rng.integers(0, 5))
        assert warped_reach(src.reach, H, 100, 90, m) == _window(every, H, 100, 90, m)
    # a point at or behind the camera: the whole output
    behind = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0 / (src.box[2] - 0.5), 0, 1.0]])
    assert warped_reach(src.reach, behind, 100, 90, 0) == (0, 0, 100, 90)


def _window(points, H, width, height, margin):
    """`warped_reach` by its definition, on all the points."""
    p = points @ H[:, :2].T + H[:, 2]
    if p[:, 2].min() <= 1e-9:
        return (0, 0, width, height)
    u, v = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    u0 = min(max(int(np.floor(u.min())) - margin, 0), width)
    v0 = min(max(int(np.floor(v.min())) - margin, 0), height)
    u1 = min(max(int(np.ceil(u.max())) + 1 + margin, 0), width)
    v1 = min(max(int(np.ceil(v.max())) + 1 + margin, 0), height)
    return (0, 0, 0, 0) if u0 >= u1 or v0 >= v1 else (u0, v0, u1, v1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(-20, 50), st.integers(-20, 50), st.booleans())
def test_paste_is_its_definition(seed: int, x: int, y: int, has_depth: bool) -> None:
    rng = np.random.default_rng(seed)
    h, w = rng.integers(3, 30, 2)
    m = rng.random((h, w)) < 0.7
    d = rng.uniform(200, 900, (h, w)).astype(np.float32) * (rng.random((h, w)) < 0.8)
    patch = Patch(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), m, d if has_depth else 0 * d)
    rgb = rng.integers(0, 256, (48, 48, 3), dtype=np.uint8)
    depth = rng.integers(100, 3000, (48, 48)).astype(np.uint16)
    front, gap = float(rng.uniform(300, 1200)), 10.0
    want_rgb, want_d = rgb.copy(), depth.copy()
    ya, xa, yb, xb = max(y, 0), max(x, 0), min(y + h, 48), min(x + w, 48)
    if ya < yb and xa < xb:  # the definition: boolean selections of the overlap
        s, ps = (slice(ya, yb), slice(xa, xb)), (slice(ya - y, yb - y), slice(xa - x, xb - x))
        mm, dd = patch.mask[ps], patch.depth[ps]
        want_rgb[s][mm] = patch.rgb[ps][mm]
        valid = mm & (dd > 0)
        region = want_d[s]
        if valid.any():
            shift = min(0.0, front - gap - float(dd[valid].max()))
            region[valid] = np.maximum(dd[valid] + np.float32(shift), 1).astype(np.uint16)
        region[mm & ~valid] = 0
    paste(rgb, depth, patch, x, y, front, gap)
    assert np.array_equal(rgb, want_rgb)
    assert np.array_equal(depth, want_d)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_nearest_depth_is_the_least_nonzero_depth_on_the_mask(seed, p_zero, p_mask) -> None:
    rng = np.random.default_rng(seed)
    d = rng.integers(1, 65536, (17, 23)).astype(np.uint16)
    d[rng.random(d.shape) < p_zero] = 0
    if seed % 5 == 0:
        d[0, 0] = 65535
    mask = rng.random(d.shape) < p_mask
    sel = d[mask & (d > 0)]
    assert nearest_depth(d, mask) == (float(sel.min()) if sel.size else None)
