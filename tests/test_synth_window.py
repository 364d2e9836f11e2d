"""The compositor's shortcuts give the samples the whole-image way would: the crop window holds
everything the object can reach, the windowed warp matches the whole warp, the rim-only feather
matches the whole-image blend, and occluders placed in a window land as on the whole crop."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from enroll.synth.blend import blend_cutout
from enroll.synth.inplane import (
    WarpSource,
    crop_intrinsics,
    homography,
    project,
    ray_rotation,
    warp_rgbd,
    warp_window,
    warped_box,
)
from enroll.synth.occlusion import Patch, _PixelPicker, place_occluders

K = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])
S = 160


def _view(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 640x480 view of an elliptical object with a smooth texture at t (metres, camera
    frame): (color, depth, mask, t). The depth is a tilted plane (0.6..0.9 m, 1 mm units)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:480, 0:640].astype(np.float64)
    cu, cv = rng.uniform(200, 440), rng.uniform(150, 330)
    a, b, th = rng.uniform(20, 70), rng.uniform(10, 60), rng.uniform(0, np.pi)
    du, dv = u - cu, v - cv
    x = (du * np.cos(th) + dv * np.sin(th)) / a
    y = (-du * np.sin(th) + dv * np.cos(th)) / b
    mask = x**2 + y**2 <= 1.0
    color = np.stack([u * 0.3 % 256, v * 0.4 % 256, (u + v) * 0.2 % 256], -1).astype(np.uint8)
    depth = (700 + 0.2 * du + 0.1 * dv).astype(np.uint16)
    t = np.linalg.solve(K, [cu, cv, 1.0]) * 0.7
    return color, depth, mask, t


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(-np.pi, np.pi), st.integers(-30, 30), st.integers(-30, 30))
def test_window_holds_the_whole_warp_and_matches_it(
    seed: int, phi: float, jx: int, jy: int
) -> None:
    color, depth, mask, t = _view(seed)
    R = ray_rotation(t, phi)
    p = project(K, R @ t)[0]
    Kc = crop_intrinsics(K, round(p[0] - S / 2 + jx), round(p[1] - S / 2 + jy))
    c_full, d_full, a_full = warp_rgbd(color, depth, mask, K, R, Kc, S, S)
    src = WarpSource.of(color, depth, mask)
    x0, y0, x1, y1 = warped_box(src.box, homography(K, R, Kc), S, S, 0)
    outside = np.ones((S, S), bool)
    outside[y0:y1, x0:x1] = False
    assert not (a_full[outside] > 0).any()  # nothing of the object outside the window
    if x0 >= x1:
        return
    c, d, a = warp_window(src, K, R, Kc, (x0, y0, x1, y1))
    win = (slice(y0, y1), slice(x0, x1))
    sil = a_full[win] >= 128
    # the same resampling, up to OpenCV's 1/32-pixel rounding of the shifted coordinates
    assert np.abs(a.astype(int) - a_full[win]).max() <= 8
    assert np.mean((a >= 128) == sil) > 0.999
    same_c = (c == c_full[win]).all(-1)[sil]
    assert same_c.size == 0 or np.mean(same_c) > 0.99
    # depth (nearest) is the rescaled source depth: equal where the same pixel was picked
    dz = np.abs(d.astype(int) - d_full[win])[sil]
    assert dz.size == 0 or (np.mean(dz <= 1) > 0.99 and dz.max() <= 40)


def _reference_feather(cut, sil, under, sigma):
    """The feathered paste as a whole-image blend (the definition)."""
    s_f = sil.astype(np.float32)
    alpha = cv2.GaussianBlur(s_f, (0, 0), sigma)
    alpha *= 2.0
    np.minimum(alpha, 1.0, out=alpha)
    alpha *= s_f
    return cv2.blendLinear(cut, under, alpha, 1.0 - alpha)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.7, 1.0, 2.5]))
def test_rim_only_feather_is_the_whole_image_blend(seed: int, sigma: float) -> None:
    rng = np.random.default_rng(seed)
    sil = np.zeros((90, 120), bool)
    for _ in range(3):  # boxes, thin lines and corners: where the blur falls under a half
        x, y = rng.integers(0, 110), rng.integers(0, 80)
        sil[y : y + rng.integers(1, 40), x : x + rng.integers(1, 50)] = True
    cut = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    under = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    want = _reference_feather(cut, sil, under, sigma)
    assert np.array_equal(blend_cutout(cut, sil, under, "feather", sigma), want)
    inplace = under.copy()
    blend_cutout(cut, sil, inplace, "feather", sigma, out=inplace)
    assert np.array_equal(inplace, want)
    hard = blend_cutout(cut, sil, under, "none", sigma)
    assert np.array_equal(hard, np.where(sil[..., None], cut, under))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.6))
def test_pixel_picker_is_nonzero_in_order(seed: int, density: float) -> None:
    img = np.random.default_rng(seed).random((23, 31)) < density
    ys, xs = np.nonzero(img)
    pick = _PixelPicker(img)
    assert [pick(j) for j in range(len(xs))] == list(zip(ys.tolist(), xs.tolist()))


def _reference_place(sil, patches, rng, limit, count_max, tries=8):
    """The occluder placement by its definition: every try pastes the patch into a copy of the
    cover and counts the covered silhouette afresh."""
    cover = np.zeros_like(sil)
    n_sil = int(sil.sum())
    count = int(rng.integers(0, count_max + 1))
    ys, xs = np.nonzero(sil)
    out = []
    for _ in range(count):
        for _ in range(tries):
            k = int(rng.integers(len(patches)))
            m = patches[k].mask
            h, w = m.shape
            j = int(rng.integers(len(xs)))
            x = int(xs[j] - rng.integers(0, w)) if rng.random() < 0.5 else int(xs[j])
            y = int(ys[j] - rng.integers(0, h)) if rng.random() < 0.5 else int(ys[j])
            trial = cover.copy()
            ya, xa, yb, xb = max(y, 0), max(x, 0), min(y + h, S), min(x + w, S)
            if ya < yb and xa < xb:
                trial[ya:yb, xa:xb] |= m[ya - y : yb - y, xa - x : xb - x]
            if (trial & sil).sum() <= limit * n_sil:
                cover = trial
                out.append((k, x, y))
                break
    return out, cover


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 0.6))
def test_occluders_placed_in_a_window_land_as_on_the_whole_crop(seed: int, limit: float) -> None:
    rng = np.random.default_rng(seed)
    sil = np.zeros((S, S), bool)
    y, x = rng.integers(10, 80), rng.integers(10, 80)
    sil[y : y + rng.integers(5, 70), x : x + rng.integers(5, 70)] = True
    patches = [
        Patch(np.zeros((h, w, 3), np.uint8), rng.random((h, w)) < 0.8, np.zeros((h, w), np.float32))
        for h, w in rng.integers(5, 60, (4, 2))
    ]
    full, cover = place_occluders(sil, patches, np.random.default_rng(seed), limit, 3)
    rows, cols = np.flatnonzero(sil.any(1)), np.flatnonzero(sil.any(0))
    y0, y1, x0, x1 = rows[0] - 3, rows[-1] + 4, cols[0] - 2, cols[-1] + 5
    y0, x0 = max(y0, 0), max(x0, 0)
    win, cover_w = place_occluders(
        sil[y0:y1, x0:x1], patches, np.random.default_rng(seed), limit, 3, origin=(x0, y0)
    )
    assert win == full  # the same occluders at the same crop pixels
    assert np.array_equal(cover_w & sil[y0:y1, x0:x1], (cover & sil)[y0:y1, x0:x1])
    ref, ref_cover = _reference_place(sil, patches, np.random.default_rng(seed), limit, 3)
    assert [(p.patch, p.x, p.y) for p in full] == ref
    assert np.array_equal(cover & sil, ref_cover & sil)
    assert np.count_nonzero(cover & sil) <= limit * np.count_nonzero(sil)


def test_an_occluder_may_cover_exactly_the_limit() -> None:
    """ "At most max_occlusion": a 5 x 5 occluder over a 40 x 40 object covers 25 of 1600
    pixels, which a limit of 1/64 admits (exactly representable, so no rounding decides)."""
    sil = np.ones((40, 40), bool)
    patch = Patch(
        np.zeros((5, 5, 3), np.uint8), np.ones((5, 5), bool), np.zeros((5, 5), np.float32)
    )
    covered = set()
    for seed in range(10):
        placed, cover = place_occluders(sil, [patch], np.random.default_rng(seed), 1 / 64, 1)
        covered.add(int(np.count_nonzero(cover & sil)))
        assert np.count_nonzero(cover & sil) <= 25
    assert 25 in covered


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(-np.pi, np.pi), st.sampled_from(["feather", "none"]))
def test_compose_pose_is_the_whole_crop_composition(seed: int, phi: float, blend: str) -> None:
    """No occluders (their random placement follows the silhouette's exact pixel count): the
    sample equals the whole-crop warp, paste, feather and encoding, but for OpenCV's rounding."""
    from enroll.synth.compositor import PoseConfig, compose_pose
    from enroll.synth.crop import red_encode
    from enroll.synth.labels import NONE

    color, depth, mask, t = _view(seed)
    T = np.eye(4)
    T[:3, 3] = t
    cfg = PoseConfig(crop=S, max_occluders=0, blend=blend, jitter_px=8.0)
    rng = np.random.default_rng(seed)
    bg = rng.integers(0, 256, (S, S, 3), dtype=np.uint8)
    bg_d = rng.integers(500, 3000, (S, S), dtype=np.uint16)
    s = compose_pose(
        WarpSource.of(color, depth, mask), K, 0.001, T, phi, bg.copy(), bg_d.copy(), [], NONE,
        cfg, np.random.default_rng(seed),
    )  # fmt: skip
    # the whole-crop way, with the same jitter draw
    R = ray_rotation(t, phi)
    jit = np.random.default_rng(seed).uniform(-8.0, 8.0, 2)
    p = project(K, R @ t)[0] + jit - (S - 1) / 2
    Kc = crop_intrinsics(K, int(np.rint(p[0])), int(np.rint(p[1])))
    assert np.allclose(s.K, Kc)
    c, d, a = warp_rgbd(color, depth, mask, K, R, Kc, S, S)
    sil = a >= 128
    rgb = blend_cutout(c, sil, bg, blend, cfg.feather_px)
    want_d = np.where(sil, d, bg_d)
    want = red_encode(rgb, sil, cfg.red_beta, cfg.red_color)
    assert np.mean(s.mask == sil) > 0.999
    same = s.mask.astype(bool) == sil
    assert np.abs(s.rgb.astype(int) - want)[same].max(initial=0) <= 8
    assert np.mean((s.rgb == want).all(-1)[same]) > 0.99
    assert np.mean(np.abs(s.depth.astype(int) - want_d)[same] <= 1) > 0.99


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.5, 1.0, 1.7, 3.0]))
def test_feather_in_a_window_with_the_margin_is_the_whole_image_feather(
    seed: int, sigma: float
) -> None:
    from enroll.synth.blend import feather_radius

    rng = np.random.default_rng(seed)
    H, W = 120, 140
    sil = np.zeros((H, W), bool)
    for _ in range(2):
        x, y = rng.integers(0, W - 5), rng.integers(0, H - 5)
        sil[y : y + rng.integers(1, 30), x : x + rng.integers(1, 30)] = True
    cut = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    under = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    whole = blend_cutout(cut, sil, under, "feather", sigma)
    m = feather_radius(sigma) + 1  # the blur's reach, and a pixel to spare
    rows, cols = np.flatnonzero(sil.any(1)), np.flatnonzero(sil.any(0))
    y0, y1 = max(rows[0] - m, 0), min(rows[-1] + 1 + m, H)
    x0, x1 = max(cols[0] - m, 0), min(cols[-1] + 1 + m, W)
    w = (slice(y0, y1), slice(x0, x1))
    part = under.copy()
    blend_cutout(cut[w], sil[w], part[w], "feather", sigma, out=part[w])
    assert np.array_equal(part, whole)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.5, 1.0, 1.7, 3.0]), st.integers(0, 3))
def test_feather_in_a_tight_window_padded_is_the_whole_image_feather(
    seed: int, sigma: float, margin: int
) -> None:
    """compose_pose's window keeps a pixel around the silhouette, not the blur's reach: the
    blur is padded with the zeros beyond it (`pad_for`), up to the image's edge, where the
    whole image's border reflects (silhouettes touching and near every edge are drawn)."""
    from enroll.synth.blend import pad_for

    rng = np.random.default_rng(seed)
    H, W = 60, 70
    sil = np.zeros((H, W), bool)
    for _ in range(2):
        x, y = rng.integers(-5, W - 2), rng.integers(-5, H - 2)
        sil[max(y, 0) : y + rng.integers(3, 30), max(x, 0) : x + rng.integers(3, 30)] = True
    cut = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    under = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    whole = blend_cutout(cut, sil, under, "feather", sigma)
    rows, cols = np.flatnonzero(sil.any(1)), np.flatnonzero(sil.any(0))
    y0, y1 = max(rows[0] - margin, 0), min(rows[-1] + 1 + margin, H)
    x0, x1 = max(cols[0] - margin, 0), min(cols[-1] + 1 + margin, W)
    w = (slice(y0, y1), slice(x0, x1))
    part = under.copy()
    pad = pad_for((x0, y0, x1, y1), W, H, sigma)
    blend_cutout(cut[w], sil[w], part[w], "feather", sigma, out=part[w], pad=pad)
    assert np.array_equal(part, whole)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 4.0), st.integers(3, 200), st.integers(3, 200))
def test_feather_blur_of_the_mask_bytes_is_opencvs_float_blur(
    seed: int, sigma: float, h: int, w: int
) -> None:
    from enroll.synth.blend import _blur

    rng = np.random.default_rng(seed)
    m = (rng.random((h, w)) < rng.uniform(0.05, 0.95)).astype(np.uint8)
    if seed % 2:  # blobs as well as speckle
        m = cv2.erode(cv2.dilate(m, None), None)
    want = cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigma)
    assert np.array_equal(_blur(m, sigma), want)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(-np.pi, np.pi), st.integers(-60, 60), st.integers(-60, 60))
def test_window_of_the_hull_holds_the_whole_warp_inside_the_boxs(
    seed: int, phi: float, jx: int, jy: int
) -> None:
    """The convex hull's image (`WarpSource.reach`) is a tighter window than the box's, and
    still nothing of the object falls outside it."""
    from enroll.synth.inplane import warped_reach

    color, depth, mask, t = _view(seed)
    if seed % 3 == 0:  # a non-convex object: two blobs
        mask = mask | np.roll(mask, (40, 90), (0, 1))
    R = ray_rotation(t, phi)
    p = project(K, R @ t)[0]
    Kc = crop_intrinsics(K, round(p[0] - S / 2 + jx), round(p[1] - S / 2 + jy))
    _, _, a_full = warp_rgbd(color, depth, mask, K, R, Kc, S, S)
    src = WarpSource.of(color, depth, mask)
    H = homography(K, R, Kc)
    x0, y0, x1, y1 = warped_reach(src.reach, H, S, S, 0)
    outside = np.ones((S, S), bool)
    outside[y0:y1, x0:x1] = False
    assert not (a_full[outside] > 0).any()
    bx0, by0, bx1, by1 = warped_box(src.box, H, S, S, 0)
    if x0 < x1:
        assert bx0 <= x0 and by0 <= y0 and x1 <= bx1 and y1 <= by1


@settings(max_examples=15, deadline=None)
@given(
    st.integers(0, 10_000),
    st.floats(-np.pi, np.pi),
    st.integers(-40, 40),
    st.sampled_from([1.0, 2.5]),
)
def test_compose_pose_feathers_its_window_as_the_whole_crop(
    seed: int, phi: float, shift: int, sigma: float
) -> None:
    """The same warped window, pasted and feathered over the whole crop (the blur seeing the
    crop's own zeros and edges), is the sample's rgb to the byte: the window's padding is the
    crop's (objects moved towards and over the crop's edges too)."""
    from enroll.synth.compositor import PoseConfig, compose_pose
    from enroll.synth.crop import crop_origin, red_encode
    from enroll.synth.inplane import inv_intrinsics, warped_reach
    from enroll.synth.labels import NONE

    color, depth, mask, t = _view(seed)
    t = t + np.array([shift, -shift, 0]) * (t[2] / 615.0)  # the origin off the view's object
    T = np.eye(4)
    T[:3, 3] = t
    cfg = PoseConfig(crop=S, max_occluders=0, jitter_px=8.0, feather_px=sigma)
    rng = np.random.default_rng(seed)
    bg = rng.integers(0, 256, (S, S, 3), dtype=np.uint8)
    bg_d = rng.integers(500, 3000, (S, S), dtype=np.uint16)
    src = WarpSource.of(color, depth, mask)
    s = compose_pose(
        src, K, 0.001, T, phi, bg.copy(), bg_d.copy(), [], NONE, cfg, np.random.default_rng(seed)
    )
    R = ray_rotation(t, phi)
    jit = np.random.default_rng(seed).uniform(-8.0, 8.0, 2)
    Kc = crop_intrinsics(K, *crop_origin(project(K, R @ t)[0], jit, S))
    x0, y0, x1, y1 = warped_reach(src.reach, Kc @ R @ inv_intrinsics(K), S, S, 1)
    c_full = np.zeros((S, S, 3), np.uint8)
    sil = np.zeros((S, S), bool)
    if x0 < x1:
        c, _, a = warp_window(src, K, R, Kc, (x0, y0, x1, y1))
        c_full[y0:y1, x0:x1], sil[y0:y1, x0:x1] = c, a >= 128
    want = red_encode(
        blend_cutout(c_full, sil, bg, "feather", cfg.feather_px), sil, 0.6, (255, 0, 0)
    )
    assert np.array_equal(s.mask.astype(bool), sil)
    assert np.array_equal(s.rgb, want)
