"""Robust ICP for partly overlapping clouds (`robust_icp`): point-to-plane pairs kept only
within a shrinking distance and with agreeing normals, Tukey-weighted, optionally symmetric and
with the plates as extra rows; and the same from many starts at once (`batch_icp`), one
vectorised solve per iteration for all of them. Registration and symmetry detection use both.

Frames: `T_dst_src` takes source points (N, 3) into the destination cloud's frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from enroll.align.grid import NearestLookup
from enroll.geometry import inv_T, make_T, rot_axis, transform_points

# A step shorter than this (radians and metres together: 0.1 mm, 0.006°, a tenth of the depth
# noise), with the distance threshold settled (shrinking by less than as much), ends the ICP.
# Converged, the robust weights keep it stepping a micrometre and a thousandth of a degree
# each iteration: on the demo objects the fine ICP ran all 20 iterations, the last 8 moving
# it 0.01 mm and 0.01° in all. (The threshold never reaches its floor, 3 rmse above it.)
CONVERGED = 1e-4


def robust_icp(
    src: np.ndarray,
    src_n: np.ndarray,
    dst_tree: cKDTree,
    dst: np.ndarray,
    dst_n: np.ndarray,
    T_init: np.ndarray,
    iters: int,
    max_dist: float,
    min_dist: float,
    normal_cos: float,
    plate: bool = False,
    symmetric: bool = False,
    point_weight: float = 0.0,
) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP that keeps to the real overlap: a pair counts only when its points
    are within the (shrinking) distance threshold and their outward normals agree (the two
    sides of a thin shell, or one sequence's unseen bottom against another's top, never
    pair), weighted by Tukey's biweight. src (N, 3), src_n (N, 3) in the source frame; dst in
    the target frame. Returns (T_dst_src (4, 4), fitness, rmse_m) at the final threshold.

    plate: src and dst are two sequences' clouds in their plate frames; then neither may sink
    under the other's plate (z < 0 there): such points are pushed up onto it. Without this,
    two half-shells that overlap only at their rim slide into each other.
    symmetric: pair dst's points with src's too (each side's rim then pulls as much as the
    other's, instead of one side's boundary dragging the answer).
    point_weight: weight of point-to-point rows beside the point-to-plane ones. Plane rows
    alone do not hold a flat or thin object (its normals nearly all along one axis) in its
    own plane: sliding and turning in it cost nothing, so noise moves it there unchecked
    (the coarse ICP took the scissors 40 mm off their true pose, so no hypothesis stayed
    near it). Weak point rows pin those directions. `register` uses them in the short ICP
    of the hypotheses only: near convergence, point rows pull at where two partial clouds
    end and bias the final pose by a millimetre or so, which the plane rows do not.
    """
    T = np.array(T_init, np.float64)
    thr = max_dist
    if symmetric or plate:
        # the reverse pairs and the plate rows need no more of dst than src has
        k = min(len(dst), max(len(src), 1))
        pick = np.random.default_rng(3).choice(len(dst), k, replace=False)
        dst_s, dst_ns = dst[pick], dst_n[pick]
    # the reverse pairs' look-up: src's own tree, built once, queried with dst moved into
    # src's frame (the same distances as moving src, without a tree per iteration)
    src_tree = cKDTree(src) if symmetric else None
    fitness, rmse = 0.0, np.inf
    for it in range(iters):
        p = transform_points(T, src)
        n_src = src_n @ T[:3, :3].T
        d, idx = dst_tree.query(p, distance_upper_bound=thr)
        ok = np.isfinite(d)
        idx_ok = idx[ok]
        q, nq = dst[idx_ok], dst_n[idx_ok]
        ok_n = np.einsum("ij,ij->i", n_src[ok], nq) > normal_cos
        pp, q, nq = p[ok][ok_n], q[ok_n], nq[ok_n]
        if len(pp) < 6:
            break
        r = np.einsum("ij,ij->i", pp - q, nq)
        w = tukey(r, thr)
        A = np.concatenate([_cross(pp, nq), nq], axis=1)
        if point_weight > 0:
            A, r, w = _point_terms(A, r, w, pp, q, thr, point_weight)
        if symmetric:
            A, r, w = _reverse_terms(
                A, r, w, p, n_src, src_tree, inv_T(T), dst_s, dst_ns, thr, normal_cos
            )
        if plate:
            A, r, w = _plate_terms(A, r, w, p, dst_s, T, thr)
        Aw = A * w[:, None]
        H = Aw.T @ A + 1e-9 * np.eye(6)
        x = np.linalg.solve(H, -Aw.T @ r)
        # a step longer than the threshold trusts a badly conditioned system: shorten it
        big = max(np.linalg.norm(x[3:]) / thr, np.linalg.norm(x[:3]) / np.radians(10.0))
        if big > 1.0:
            x = x / big
        dT = make_T(small_rot(x[:3]), x[3:])
        T = dT @ T
        fitness = len(pp) / len(src)
        rmse = float(np.sqrt(np.mean(r[: len(pp)] ** 2)))  # the plane rows come first
        # shrink towards the noise level as it converges
        shrunk = max(min_dist, min(thr, 3.0 * rmse + min_dist))
        if np.linalg.norm(x) < CONVERGED and thr - shrunk < CONVERGED:
            break
        thr = shrunk
    return T, fitness, rmse


def batch_icp(
    src: np.ndarray,
    src_n: np.ndarray,
    dst_tree: NearestLookup,
    dst: np.ndarray,
    dst_n: np.ndarray,
    T_init: np.ndarray,
    iters: int,
    max_dist: float,
    min_dist: float,
    normal_cos: float,
    plate: bool = False,
    point_weight: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`robust_icp` (without `symmetric`) from H starts at once: T_init (H, 4, 4). Returns
    (T_dst_src (H, 4, 4), fitness (H,), rmse_m (H,)).

    The hypotheses' short ICPs are many small problems; run one by one, Python's overhead
    per iteration costs more than the arithmetic. Here every start's pairs come from one
    k-d tree query and its normal equations from one batched product: rejected pairs get
    weight 0 instead of being dropped, so the arrays keep their shapes.
    """
    T = np.array(T_init, np.float64).copy()
    H, N = len(T), len(src)
    thr = np.full(H, max_dist)
    live = np.ones(H, bool)
    fitness, rmse = np.zeros(H), np.full(H, np.inf)
    if plate:
        k = min(len(dst), max(N, 1))
        dst_s = dst[np.random.default_rng(3).choice(len(dst), k, replace=False)]
    for _ in range(iters):
        if not live.any():
            break
        h = np.flatnonzero(live)
        R, t, th = T[h, :3, :3], T[h, :3, 3], thr[h]
        Rt = R.transpose(0, 2, 1)
        p = np.matmul(src[None], Rt) + t[:, None]
        n_src = np.matmul(src_n[None], Rt)
        d, idx = dst_tree.query(p.reshape(-1, 3), distance_upper_bound=float(th.max()))
        d, idx = d.reshape(len(h), N), np.minimum(idx, len(dst) - 1).reshape(len(h), N)
        q, nq = dst[idx], dst_n[idx]
        ok = (d < th[:, None]) & (np.einsum("hni,hni->hn", n_src, nq) > normal_cos)
        n_ok = ok.sum(1)
        stop = n_ok < 6  # too little overlap: keep the pose as it is
        r = np.einsum("hni,hni->hn", p - q, nq)
        w = tukey(r, th[:, None]) * ok
        Hm, g = _normal_equations(_rows(p, nq), w, r)
        if point_weight > 0:
            D = p - q
            wt = point_weight * tukey(np.linalg.norm(D, axis=2), th[:, None]) * ok
            dH, dg = _point_equations(p, D, wt)
            Hm += dH
            g += dg
        if plate:
            ez = np.array([0.0, 0.0, 1.0])
            z = p[..., 2]
            wl = tukey(z, 3 * th[:, None]) * (z < 0)
            dH, dg = _normal_equations(_rows(p, ez), wl, z)
            Hm += dH
            g += dg
            n_pl = R[:, :, 2]  # the source plate's up axis, in dst
            zs = np.einsum("hi,hmi->hm", n_pl, dst_s[None] - t[:, None])
            wu = tukey(zs, 3 * th[:, None]) * (zs < 0)
            qd = np.broadcast_to(dst_s, (len(h),) + dst_s.shape)
            dH, dg = _normal_equations(_rows(qd, n_pl[:, None]), wu, -zs)  # rows negated
            Hm += dH
            g += dg
        x = np.linalg.solve(Hm + 1e-9 * np.eye(6), -g[..., None])[..., 0]
        big = np.maximum(
            np.linalg.norm(x[:, 3:], axis=1) / th, np.linalg.norm(x[:, :3], axis=1) / np.radians(10)
        )
        x = x / np.maximum(big, 1.0)[:, None]
        x[stop] = 0.0
        for j, hj in enumerate(h):
            if stop[j]:
                continue
            T[hj] = make_T(small_rot(x[j, :3]), x[j, 3:]) @ T[hj]
        fit_h = n_ok / N
        rm = np.sqrt((r**2 * ok).sum(1) / np.maximum(n_ok, 1))
        fitness[h] = np.where(stop, fitness[h], fit_h)
        rmse[h] = np.where(stop, rmse[h], rm)
        shrunk = np.maximum(min_dist, np.minimum(th, 3.0 * rm + min_dist))
        done = stop | ((np.linalg.norm(x, axis=1) < CONVERGED) & (th - shrunk < CONVERGED))
        live[h[done]] = False
        thr[h] = shrunk
    return T, fitness, rmse


def _normal_equations(A: np.ndarray, w: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched weighted least squares: A (H, N, 6), w (H, N), r (H, N) -> (H, 6, 6) A^T W A
    and (H, 6) A^T W r."""
    Aw = A * w[..., None]
    return np.matmul(Aw.transpose(0, 2, 1), A), np.matmul(Aw.transpose(0, 2, 1), r[..., None])[
        ..., 0
    ]


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b along the last axis, a (..., 3), b broadcastable to it."""
    b = np.broadcast_to(b, a.shape)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _rows(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(H, N, 6) point-to-plane rows [p × n, n] for p (H, N, 3), n broadcastable to it."""
    out = np.empty(p.shape[:-1] + (6,))
    out[..., :3] = _cross3(p, n)
    out[..., 3:] = n
    return out


def _point_equations(p: np.ndarray, D: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations of the point-to-point rows [p × e_k, e_k] (offset D_k, k = x, y,
    z) summed in closed form: the three rows of a point stack to [C, I] with C = [p]×ᵀ, so
    CᵀC = |p|² I - p pᵀ. p, D (H, N, 3), w (H, N) -> (H, 6, 6), (H, 6)."""
    sw = w.sum(1)
    swp = np.einsum("hn,hni->hi", w, p)
    wp = p * w[..., None]
    Hm = np.zeros((len(p), 6, 6))
    pp = np.einsum("hni,hni->h", wp, p)
    Hm[:, :3, :3] = pp[:, None, None] * np.eye(3) - np.matmul(wp.transpose(0, 2, 1), p)
    S = _skew(swp)
    Hm[:, :3, 3:] = S
    Hm[:, 3:, :3] = -S
    Hm[:, 3:, 3:] = sw[:, None, None] * np.eye(3)
    g = np.concatenate(
        [np.einsum("hn,hni->hi", w, _cross3(p, D)), np.einsum("hn,hni->hi", w, D)], 1
    )
    return Hm, g


def _skew(v: np.ndarray) -> np.ndarray:
    """(H, 3, 3) [v]× for v (H, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _point_terms(
    A: np.ndarray,
    r: np.ndarray,
    w: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    thr: float,
    weight: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three rows per pair (moved src point p (M, 3), its dst match q (M, 3)): the offset
    p - q along each axis e_k, whose derivative is [p × e_k, e_k]."""
    d = p - q
    wt = weight * tukey(np.linalg.norm(d, axis=1), thr)
    # p × e_x = (0, z, -y), p × e_y = (-z, 0, x), p × e_z = (y, -x, 0)
    rows = np.zeros((3 * len(p), 6))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    m = len(p)
    rows[:m, 1], rows[:m, 2], rows[:m, 3] = z, -y, 1.0
    rows[m : 2 * m, 0], rows[m : 2 * m, 2], rows[m : 2 * m, 4] = -z, x, 1.0
    rows[2 * m :, 0], rows[2 * m :, 1], rows[2 * m :, 5] = y, -x, 1.0
    return (
        np.concatenate([A, rows]),
        np.concatenate([r, d[:, 0], d[:, 1], d[:, 2]]),
        np.concatenate([w, wt, wt, wt]),
    )


def _reverse_terms(
    A: np.ndarray,
    r: np.ndarray,
    w: np.ndarray,
    p: np.ndarray,
    n_p: np.ndarray,
    src_tree: cKDTree,
    T_src_dst: np.ndarray,
    dst: np.ndarray,
    dst_n: np.ndarray,
    thr: float,
    normal_cos: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows pairing each dst point with its nearest moved src point p (N, 3), normals n_p:
    found in `src_tree` (of the unmoved src points, p's rows in order) with dst moved by
    T_src_dst (4, 4), the inverse of the current pose."""
    d, idx = src_tree.query(transform_points(T_src_dst, dst), distance_upper_bound=thr)
    ok = np.isfinite(d)
    q, pi, ni = dst[ok], p[idx[ok]], n_p[idx[ok]]
    good = np.einsum("ij,ij->i", dst_n[ok], ni) > normal_cos
    q, pi, ni = q[good], pi[good], ni[good]
    if not len(q):
        return A, r, w
    rr = np.einsum("ij,ij->i", q - pi, ni)
    rows = np.concatenate([-_cross(pi, ni), -ni], axis=1)
    return (
        np.concatenate([A, rows]),
        np.concatenate([r, rr]),
        np.concatenate([w, tukey(rr, thr)]),
    )


def _plate_terms(
    A: np.ndarray,
    r: np.ndarray,
    w: np.ndarray,
    p: np.ndarray,
    dst: np.ndarray,
    T: np.ndarray,
    thr: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Add the plates' rows to the ICP system: points of either sequence under the other's
    plate (z < 0 in its plate frame) are pushed up onto it. p: src points in the dst frame
    (N, 3); dst (M, 3); T the current T_dst_src."""
    ez = np.array([0.0, 0.0, 1.0])
    rows, res, ws = [A], [r], [w]
    low = p[p[:, 2] < 0]
    if len(low):
        rows.append(np.concatenate([_cross(low, ez), np.tile(ez, (len(low), 1))], 1))
        res.append(low[:, 2])
        ws.append(tukey(low[:, 2], 3 * thr))
    z_src = transform_points(inv_T(T), dst)[:, 2]
    under = z_src < 0  # dst under src's plate, which moves with T
    if under.any():
        n_pl = T[:3, :3] @ ez
        qd = dst[under]
        rows.append(np.concatenate([-_cross(qd, n_pl), -np.tile(n_pl, (len(qd), 1))], 1))
        res.append(z_src[under])
        ws.append(tukey(z_src[under], 3 * thr))
    return np.concatenate(rows), np.concatenate(res), np.concatenate(ws)


def tukey(r: np.ndarray, c: float) -> np.ndarray:
    """Tukey's biweight of residuals r at scale c: (1 - (r/c)²)² inside |r| < c, 0 beyond."""
    u = np.minimum((r / c) ** 2, 1.0)
    return (1.0 - u) ** 2


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b for (N, 3) a and (N, 3) or (3,) b (np.cross costs more than the
    arithmetic at these sizes, and the ICP calls it every iteration)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def small_rot(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by the rotation vector w (3,) (axis times angle, radians)."""
    ang = float(np.linalg.norm(w))
    return np.eye(3) if ang < 1e-12 else rot_axis(w / ang, ang)
