"""Registering one sequence's cloud onto another's: many hypotheses, scored by the views.

Pipeline (`register`): hypotheses from FPFH matches (a seeded RANSAC of our own, so the
answer does not depend on thread scheduling), from matching the clouds' principal frames
(every proper sign choice), and 180° flips of each about the reference's principal axes;
all are refined at once by a short robust ICP (`batch_icp`), then scored by what the views
say (`enroll.align.evidence`): the share of points that contradict a mask, a depth map or the
plate, in both directions, and the chromaticity where the clouds overlap. The best few are
refined by the fine trimmed ICP and moved to the middle of the shifts the views accept
(`polish`); the margin to the runner-up (the best hypothesis that differs by more than
`distinct_deg` / `distinct_m`) says how sure the answer is. Last, `rest` lays what either
sequence saw of the other's resting face onto that one's plate, where the surfaces' own
overlap does not already hold the height and the tilt (a thin object turned over).

Frames: `T_b_a` takes points of sequence a's plate frame into sequence b's (b the reference).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from enroll.align.evidence import EvidenceConfig, ViewStack, pair_evidence
from enroll.align.grid import NearestGrid, NearestLookup
from enroll.align.icp import batch_icp, robust_icp, small_rot, tukey
from enroll.align.views import SequenceData, ViewData
from enroll.clouds import backproject
from enroll.devices.base import Intrinsics
from enroll.geometry import inv_T, make_T, rot_axis, rotation_angle, transform_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RegistrationConfig:
    """coarse_voxel_m: grid for features, hypotheses and scoring. fine_voxel_m: grid for the
    final ICP. polish_*: the shifts scored by the views after it (step, steps either way,
    rounds over the axes, score tolerance: see `polish`). ransac_*: global registration
    (seed, samples, distinct answers kept). icp_*: the robust
    ICP (distance threshold, normal agreement, iterations). distinct_*: how far two hypotheses
    must be apart to count as different answers (for the margin and for stepping through)."""

    coarse_voxel_m: float = 0.005
    fine_voxel_m: float = 0.003
    ransac_seed: int = 0
    ransac_iterations: int = 4000
    # three distinct RANSAC answers (each with its flips): with one, which start the fine
    # ICP of a flat object turned over began from was the seed's choice (a sticky-note pad
    # 1.6° off with seed 0, 0.5° with more answers to choose among)
    ransac_keep: int = 3
    flips: bool = True
    icp_coarse_iters: int = 10
    icp_coarse_points: int = 800
    icp_fine_iters: int = 20
    icp_fine_points: int = 2500
    refine_best: int = 3
    plate: bool = True
    symmetric: bool = True
    gate_margin: float = 0.02
    same_deg: float = 3.0
    start_deg: float = 10.0
    start_m: float = 0.01
    same_m: float = 0.003
    icp_max_dist_m: float = 0.008
    icp_min_dist_m: float = 0.002
    icp_normal_cos: float = 0.5
    icp_point_weight: float = 0.1  # the hypotheses' short ICP only (see robust_icp)
    score_points: int = 1000
    grid_cell_m: float = 0.0015
    colour_tol: float = 0.05
    distinct_deg: float = 10.0
    distinct_m: float = 0.01
    polish_step_m: float = 0.001
    polish_steps: int = 4
    polish_sweeps: int = 2
    polish_tol: float = 0.006
    polish_margin: float = 0.05
    rest: bool = True
    rest_band_m: float = 0.01
    rest_min_points: int = 30
    rest_pivot_m: float = 0.01
    rest_pair_stiffness: float = 10.0
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)


@dataclass(frozen=True)
class Hypothesis:
    """A candidate T_b_a with its scores: violate (mean of both directions' shares of points
    contradicting the views, lower is better), agree (mean share on a measured surface),
    fitness / rmse_m (ICP overlap within the threshold) and where it came from."""

    T_b_a: np.ndarray
    violate: float
    agree: float
    fitness: float
    rmse_m: float
    source: str
    colour: float = 0.0

    @property
    def views(self) -> float:
        """Consistency with the views (no point contradicted) and with the print (colours
        agree where the clouds overlap); higher is better."""
        return 1.0 - 3.0 * self.violate + 0.3 * self.colour

    @property
    def score(self) -> float:
        """Higher is better: `views`, then overlap."""
        return self.views + 0.05 * self.agree


@dataclass(frozen=True)
class Registration:
    """The best hypothesis and the distinct runners-up, best first (`alternatives[0]` is
    `best`). margin: best score minus the runner-up's (1.0 when there is none)."""

    best: Hypothesis
    alternatives: tuple[Hypothesis, ...]
    seconds: float

    @property
    def margin(self) -> float:
        if len(self.alternatives) < 2:
            return 1.0
        return self.best.score - self.alternatives[1].score


# ---------------------------------------------------------------- clouds


@dataclass(frozen=True)
class Prepared:
    """A sequence ready for registration: coarse and fine clouds (points, normals), FPFH
    features of the coarse one, principal frame (centre (3,), axes (3, 3) columns), score
    points and views. lookup_coarse: the coarse cloud's nearest points for the hypotheses' short
    ICP (a `NearestGrid`, or its k-d tree when `grid_cell_m` is 0). plate_z: the plate's
    height as this sequence's depth measured it around the object (m, plate frame; see
    `plate_level`)."""

    coarse: np.ndarray
    coarse_n: np.ndarray
    fine: np.ndarray
    fine_n: np.ndarray
    fpfh: o3d.pipelines.registration.Feature
    center: np.ndarray
    axes: np.ndarray
    score_pts: np.ndarray
    score_rgb: np.ndarray
    coarse_rgb: np.ndarray
    stack: ViewStack
    tree_coarse: cKDTree
    tree_fine: cKDTree
    lookup_coarse: NearestLookup
    plate_z: float = 0.0


def prepare(seq: SequenceData, config: RegistrationConfig = RegistrationConfig()) -> Prepared:
    pcd = seq.cloud()
    v = config.coarse_voxel_m
    c = pcd.voxel_down_sample(v)
    c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(2.5 * v, 30))
    _orient_like(c, pcd)
    f = o3d.pipelines.registration.compute_fpfh_feature(
        c, o3d.geometry.KDTreeSearchParamHybrid(5 * v, 100)
    )
    fine = pcd.voxel_down_sample(config.fine_voxel_m)
    fine_p = np.asarray(fine.points)
    cp = np.asarray(c.points)
    center = fine_p.mean(0)
    w, U = np.linalg.eigh(np.cov((fine_p - center).T))
    U = U[:, ::-1]  # largest spread first
    if np.linalg.det(U) < 0:
        U[:, 2] = -U[:, 2]
    rng = np.random.default_rng(0)
    pick = rng.choice(len(cp), min(config.score_points, len(cp)), replace=False)
    rgb = chroma(np.asarray(c.colors))
    tree = cKDTree(cp)
    return Prepared(
        cp,
        np.asarray(c.normals),
        fine_p,
        _unit_rows(np.asarray(fine.normals)),
        f,
        center,
        U,
        cp[pick],
        rgb[pick],
        rgb,
        ViewStack(seq.views, config.evidence),
        tree,
        cKDTree(fine_p),
        # the hypotheses' short ICP looks up the coarse cloud, this far out at most
        NearestGrid(cp, config.grid_cell_m, 2 * config.icp_max_dist_m)
        if config.grid_cell_m > 0
        else tree,
        plate_level(seq.views, center),
    )


def plate_level(views: tuple[ViewData, ...], center: np.ndarray, radius_m: float = 0.15) -> float:
    """The plate's height (m, plate frame) as the depth measured it: the median height of
    the pixels outside the masks that lie on the plate (within 5 mm of z = 0, and within
    `radius_m` of the cloud's centre (3,) across the plate), over every fourth view.

    The calibration places the plate by its pattern, not by depth, so this is the depth's
    bias towards the camera (the SR300 and its simulation measure surfaces about a
    millimetre near; where depth rectangles overlap on registration the nearest wins); 0 when
    no plate pixel is seen."""
    zs = []
    for v in views[::4]:
        h, w = v.depth_m.shape
        p_cam, _ = backproject(v.depth_m, ~v.mask & (v.depth_m > 0), Intrinsics.from_K(v.K, w, h))
        p = transform_points(inv_T(v.T_cam_plate), p_cam)
        near = (np.abs(p[:, 2]) < 0.005) & (
            np.hypot(p[:, 0] - center[0], p[:, 1] - center[1]) < radius_m
        )
        zs.append(p[near, 2])
    allz = np.concatenate(zs) if zs else np.zeros(0)
    return float(np.median(allz)) if len(allz) > 100 else 0.0


def _orient_like(c: o3d.geometry.PointCloud, ref: o3d.geometry.PointCloud) -> None:
    """Turn re-estimated normals to agree with the fused cloud's (which point outwards)."""
    tree = cKDTree(np.asarray(ref.points))
    _, idx = tree.query(np.asarray(c.points))
    n = np.asarray(c.normals)
    flip = np.einsum("ij,ij->i", n, np.asarray(ref.normals)[idx]) < 0
    n[flip] *= -1
    c.normals = o3d.utility.Vector3dVector(n)


def _unit_rows(n: np.ndarray) -> np.ndarray:
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


# ---------------------------------------------------------------- hypotheses


def _ransac(a: Prepared, b: Prepared, config: RegistrationConfig) -> list[np.ndarray]:
    """Up to `ransac_keep` distinct T_b_a from FPFH matches, best supported first.

    Our own RANSAC rather than open3d's: that one runs its trials on every core, and which
    thread finds the winning sample changes from run to run, seed or not (different answers,
    so flickering tests). Here a seeded batch of `ransac_iterations` samples of three mutual
    feature matches, each checked for similar edge lengths, is solved at once (batched
    Kabsch) and counted against every match; keeping several distinct answers instead of the
    one best lets the views choose among the shapes' near-symmetries.
    """
    fa = np.asarray(a.fpfh.data).T
    fb = np.asarray(b.fpfh.data).T
    _, ab = cKDTree(fb).query(fa)
    _, ba = cKDTree(fa).query(fb)
    mutual = np.flatnonzero(ba[ab] == np.arange(len(fa)))
    # too few mutual matches to carry a sample: all of a's nearest matches instead
    ia = mutual if len(mutual) >= 30 else np.arange(len(fa))
    src, dst = a.coarse[ia], b.coarse[ab[ia]]
    if len(src) < 3 or len(np.unique(ab[ia])) < 3:
        log.debug("FPFH matches too alike for RANSAC (%d distinct)", len(np.unique(ab[ia])))
        return []
    rng = np.random.default_rng(config.ransac_seed)
    tri = rng.integers(0, len(src), (config.ransac_iterations, 3))
    ps, qs = src[tri], dst[tri]  # (M, 3, 3): sample, point, xyz
    # the three pairwise distances must agree within 10 % (a rigid motion keeps them)
    la = np.linalg.norm(ps - np.roll(ps, 1, axis=1), axis=2)
    lb = np.linalg.norm(qs - np.roll(qs, 1, axis=1), axis=2)
    ok = np.all(
        (np.minimum(la, lb) > 0.9 * np.maximum(la, lb)) & (la > 2 * config.coarse_voxel_m), 1
    )
    ps, qs = ps[ok], qs[ok]
    if not len(ps):
        return []
    cp, cq = ps.mean(1, keepdims=True), qs.mean(1, keepdims=True)
    H = np.matmul((ps - cp).transpose(0, 2, 1), qs - cq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.matmul(U, Vt)))
    Vt[:, 2] *= d[:, None]
    Rm = np.matmul(U, Vt).transpose(0, 2, 1)  # (M, 3, 3): q = R p + t
    t = cq[:, 0] - np.einsum("mij,mj->mi", Rm, cp[:, 0])
    thr2 = (1.5 * config.coarse_voxel_m) ** 2
    counts = np.empty(len(Rm), np.int64)
    for i in range(0, len(Rm), 256):  # bounded memory: (256, matches, 3)
        moved = np.einsum("mij,nj->mni", Rm[i : i + 256], src) + t[i : i + 256, None]
        counts[i : i + 256] = (((moved - dst[None]) ** 2).sum(2) < thr2).sum(1)
    out: list[np.ndarray] = []
    for m in np.argsort(-counts, kind="stable"):
        if len(out) >= config.ransac_keep or counts[m] < 3:
            break
        # refit on the sample's inliers (Kabsch), then keep if unlike those kept
        res = ((src @ Rm[m].T + t[m] - dst) ** 2).sum(1) < thr2
        T = _kabsch(src[res], dst[res])
        if all(
            np.degrees(rotation_angle(T[:3, :3] @ K[:3, :3].T)) > config.distinct_deg for K in out
        ):
            out.append(T)
    return out


def _kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(4, 4) the least-squares rigid motion taking (N, 3) p onto (N, 3) q."""
    cp, cq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Rm = (U @ D @ Vt).T
    return make_T(Rm, cq - Rm @ cp)


def _signed_permutations() -> list[np.ndarray]:
    """The 24 proper rotations that permute and flip the coordinate axes (the cube's group)."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


_CUBE = _signed_permutations()


def _principal(a: Prepared, b: Prepared) -> list[np.ndarray]:
    """T_b_a taking a's principal axes onto b's, in each of the 24 ways (a partial cloud's
    axes may come in another order than the whole object's), box-centred."""
    out = []
    for M in _CUBE:
        R = b.axes @ M @ a.axes.T
        # of the two translations, the one that sinks fewer points into either plate
        out.append(
            min(
                (_box_aligned(R, a, b), _box_aligned(R, a, b, contact=True)),
                key=lambda T: _sunk(T, a, b),
            )
        )
    return out


def _sunk(T_b_a: np.ndarray, a: Prepared, b: Prepared, tol: float = 0.004) -> int:
    """Points of a under b's plate plus points of b under a's, at T_b_a."""
    za = transform_points(T_b_a, a.score_pts)[:, 2]
    zb = transform_points(inv_T(T_b_a), b.score_pts)[:, 2]
    return int((za < -tol).sum() + (zb < -tol).sum())


def _box_center(p: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(3,) centre of the robust bounding box of (N, 3) points along the columns of `axes`.

    Each sequence's cloud spans the whole object in every direction (the side views reach
    down to the plate) though it lacks the bottom, so box centres match where centroids of
    two half-shells do not."""
    q = p @ axes
    lo, hi = np.percentile(q, [0.5, 99.5], axis=0)
    return axes @ (0.5 * (lo + hi))


def _box_aligned(R: np.ndarray, a: Prepared, b: Prepared, contact: bool = False) -> np.ndarray:
    """T_b_a with rotation R and the translation that matches the two clouds' box centres.

    contact: along the plate's up axis, rest a's lowest points on b's plate instead (an object
    that curves under its rim hides its lower sides from every camera, so its box falls short
    of the plate; but the other sequence saw that underside, whose lowest point touches it).
    """
    pa = a.coarse @ R.T
    ca = _box_center(pa, b.axes)
    cb = _box_center(b.coarse, b.axes)
    t = cb - ca
    if contact:
        t[2] = -float(np.percentile(pa[:, 2], 0.5))
    return make_T(R, t)


def _flips(T: np.ndarray, b: Prepared) -> list[np.ndarray]:
    """T turned 180° about each of b's principal axes through b's centre."""
    out = []
    for k in range(3):
        F = rot_axis(b.axes[:, k], np.pi)
        out.append(make_T(F, b.center - F @ b.center) @ T)
    return out


def hypotheses(
    a: Prepared, b: Prepared, config: RegistrationConfig
) -> list[tuple[str, np.ndarray]]:
    """Starting guesses for T_b_a, each named by its source."""
    hs: list[tuple[str, np.ndarray]] = []
    for k, T in enumerate(_ransac(a, b, config)):
        hs.append((f"ransac{k}", T))
    if config.flips:
        for name, T in list(hs):
            hs += [(f"{name}-flip{k}", F) for k, F in enumerate(_flips(T, b))]
    # each again with the box-centred translation
    hs += [(f"{name}-box", _box_aligned(T[:3, :3], a, b)) for name, T in list(hs)]
    hs += [(f"principal{k}", T) for k, T in enumerate(_principal(a, b))]
    return hs


# ---------------------------------------------------------------- scoring and the pipeline


def score(
    T_b_a: np.ndarray,
    a: Prepared,
    b: Prepared,
    config: RegistrationConfig,
    source: str,
    fitness: float = 0.0,
    rmse: float = 0.0,
) -> Hypothesis:
    """T_b_a (4, 4) scored by the views and the print (`Hypothesis`)."""
    return score_many(T_b_a[None], a, b, config, source, [fitness], [rmse])[0]


# hypotheses scored in one pass at most: (V, chunk · score_points) arrays of a few MB
_SCORE_CHUNK = 16


def score_many(
    Ts_b_a: np.ndarray,
    a: Prepared,
    b: Prepared,
    config: RegistrationConfig,
    source: str | Sequence[str],
    fitness: Sequence[float] | None = None,
    rmse: Sequence[float] | None = None,
) -> list[Hypothesis]:
    """`score` of (K, 4, 4) hypotheses, projected into the views in chunks of a few (a
    quarter cheaper than one at a time); `source`: one name for all, or one each."""
    k = len(Ts_b_a)
    names = [source] * k if isinstance(source, str) else list(source)
    fits = list(fitness) if fitness is not None else [0.0] * k
    rmses = list(rmse) if rmse is not None else [0.0] * k
    out: list[Hypothesis] = []
    for i in range(0, k, _SCORE_CHUNK):
        Ts = Ts_b_a[i : i + _SCORE_CHUNK]
        evs = pair_evidence(Ts, a.score_pts, a.stack, b.score_pts, b.stack, config.evidence)
        colours = _colour_agreement(Ts, a, b, config)
        for j, ((e_ab, e_ba), c) in enumerate(zip(evs, colours)):
            out.append(
                Hypothesis(
                    Ts[j].copy(),
                    0.5 * (e_ab.violate + e_ba.violate),
                    0.5 * (e_ab.agree + e_ba.agree),
                    fits[i + j],
                    rmses[i + j],
                    names[i + j],
                    c,
                )
            )
    return out


def chroma(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) colours as chromaticity (each row summing to 1; near-black rows damped)."""
    return rgb / np.maximum(rgb.sum(1, keepdims=True), 0.05)


def _colour_agreement(
    Ts_b_a: np.ndarray, a: Prepared, b: Prepared, config: RegistrationConfig
) -> list[float]:
    """Per hypothesis of (K, 4, 4) Ts_b_a: the share of a's score points lying on b's surface
    (within the coarse voxel) whose chromaticity matches b's there (within `colour_tol`); 0
    when fewer than 10 lie on it. Tells a geometric near-symmetry (a pouch turned end for end)
    from the truth.

    Chromaticity only: the lamp stays put while the plate turns, so a point's brightness is
    mostly how its face is turned to the lamp, which each resting pose changes. Compared with
    brightness, up-facing faces of one sequence matched up-facing faces of the other, which
    favoured answers keeping the same side up (a grey pybullet blob turned end for end
    "matched" 0.62 against 0.23 at the truth); chromaticity gives such an object no say."""
    p = np.concatenate([transform_points(T, a.score_pts) for T in Ts_b_a])
    d, idx = b.tree_coarse.query(p, distance_upper_bound=config.coarse_voxel_m)
    n = len(a.score_pts)
    out = []
    for i in range(len(Ts_b_a)):
        ok = np.isfinite(d[i * n : (i + 1) * n])
        if ok.sum() < 10:
            out.append(0.0)
            continue
        near = idx[i * n : (i + 1) * n][ok]
        match = chroma_match(a.score_rgb[ok], b.coarse_rgb[near], config.colour_tol)
        out.append(float(np.mean(match)))
    return out


def chroma_match(chroma_a: np.ndarray, chroma_b: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: rows of two (N, 3) chromaticity arrays (`chroma`) within tol of each other."""
    return np.linalg.norm(chroma_a - chroma_b, axis=1) < tol


def refine(
    a: Prepared,
    b: Prepared,
    T_b_a: np.ndarray,
    config: RegistrationConfig = RegistrationConfig(),
    source: str = "refine",
    gate: bool = True,
) -> Hypothesis:
    """The fine robust ICP from T_b_a (where the person left it), scored. gate: when the
    views score the start higher than ICP's answer, keep the start."""
    k = min(len(a.fine), config.icp_fine_points)
    sub = np.random.default_rng(2).choice(len(a.fine), k, replace=False)
    T, fit, rmse = robust_icp(
        a.fine[sub],
        a.fine_n[sub],
        b.tree_fine,
        b.fine,
        b.fine_n,
        T_b_a,
        config.icp_fine_iters,
        config.icp_max_dist_m,
        config.icp_min_dist_m,
        config.icp_normal_cos,
        config.plate,
        config.symmetric,
    )
    h = score(T, a, b, config, source, fit, rmse)
    if gate:
        # ICP minimises distances over what overlaps, which two half-shells can lower by
        # sliding into each other; the views have the last word
        f0, r0 = overlap(a.fine[sub], a.fine_n[sub], b, T_b_a, config)
        start = score(T_b_a, a, b, config, source, f0, r0)
        if start.score > h.score + config.gate_margin:
            return start
    return h


def polish(
    h: Hypothesis, a: Prepared, b: Prepared, config: RegistrationConfig = RegistrationConfig()
) -> Hypothesis:
    """Move h along each of the plate's axes to the middle of the shifts the views accept:
    shifts by multiples of `polish_step_m`, `polish_steps` of them either way, are scored
    (`Hypothesis.views`), and of the run of shifts around the best that score within
    `polish_tol` of it, the middle is taken; `polish_sweeps` rounds over the three axes.

    The fine ICP's minimum lies millimetres off the truth when the two clouds overlap only
    at a rim or a band (a thin object turned over, a brush on its side); the views still
    pin where the object was and was not, but only to within a plateau a few millimetres
    wide (a point counts as contradicted or not). Climbing to the first best shift stopped
    at the plateau's edge on the start's side (6.5 mm off on the sticky-note pad); its middle
    is the estimate that is off least however the truth lies in it. Turns are left to the
    ICP: searched over on the views' counts as well, they overfit them.
    """
    offs = config.polish_step_m * np.arange(-config.polish_steps, config.polish_steps + 1)
    T = h.T_b_a
    for _ in range(config.polish_sweeps):
        for e in np.eye(3):
            shifted = np.stack([make_T(np.eye(3), o * e) @ T for o in offs])
            v = np.array([s.views for s in score_many(shifted, a, b, config, h.source)])
            lo, hi = best_run(v, config.polish_tol)
            T = make_T(np.eye(3), 0.5 * (offs[lo] + offs[hi]) * e) @ T
    best = score(T, a, b, config, h.source)
    f, r = overlap(a.fine, a.fine_n, b, best.T_b_a, config)
    return Hypothesis(best.T_b_a, best.violate, best.agree, f, r, h.source + "-polish", best.colour)


def rest(
    h: Hypothesis, a: Prepared, b: Prepared, config: RegistrationConfig = RegistrationConfig()
) -> Hypothesis:
    """Lay each sequence's view of the other's resting face onto that one's plate: turn h
    about the plate's horizontal axes and move it along its up axis (3 unknowns, in b's plate
    frame) so that the downward-facing points (within 18° of down) of a near b's plate, and
    of b near a's, lie at the contact level; kept when the views accept it (`views` within
    `polish_tol` of h's). h unchanged when fewer than `rest_min_points` such points exist.

    Why: when a sequence sees the face another rested on (a thin object turned over), the
    two clouds overlap only at the rim, along vertical walls, whose pairs do not hold the
    height or the tilt; nor do the views, within a plateau of several millimetres, and the
    clouds' depth bias (each surface measured about a millimetre outside, so a thin object's
    two halves make it too thick) tilts that plateau towards the thinner model. The
    resting face lay on the plate: the contact level is the plate as b's depth measured it
    (`plate_z`) less b's bias (the real plate) less a's (a's surfaces lie outside), each
    bias estimated by the sequence's own `plate_z`: so -a.plate_z in b's frame. Turns about axes along which the
    points spread less than `rest_pivot_m` are damped (a cylinder's contact line does not
    say how far it rolls)."""
    T = h.T_b_a.copy()
    ez = np.array([0.0, 0.0, 1.0])
    scale = config.rest_band_m
    m: np.ndarray | None = None
    H_pairs = np.zeros((3, 3))
    x_total = np.zeros(3)
    used = 0
    for _ in range(8):
        R, t = T[:3, :3], T[:3, 3]
        p = a.fine @ R.T + t  # a in b's frame
        n_p = a.fine_n @ R.T
        # the level a's points of b's resting face lie at: b's plate as measured, less b's
        # bias (the real plate), less a's (a's surfaces lie outside): -a.plate_z
        rz = p[:, 2] + a.plate_z
        sel_a = (n_p[:, 2] < -_DOWN_COS) & (np.abs(rz) < config.rest_band_m)
        n_pl = R @ ez  # a's up axis, in b's frame
        rq = (b.fine - t) @ n_pl + b.plate_z
        sel_b = (b.fine_n @ n_pl < -_DOWN_COS) & (np.abs(rq) < config.rest_band_m)
        used = int(sel_a.sum() + sel_b.sum())
        if used < config.rest_min_points:
            return h
        if m is None:
            # turn about the resting points' centre (turns and lift then decouple); the
            # surfaces' own pairs resist a move as much as they pin it, where the clouds
            # overlap on faces that are not vertical (their stiffness at h, not their pull:
            # the fine ICP has had its say)
            m = np.concatenate([p[sel_a], b.fine[sel_b]]).mean(0)
            H_pairs = config.rest_pair_stiffness * _pair_stiffness(a, b, T, m, config)
        # unknowns (w_x, w_y, t_z) of a small motion about m in b's frame, applied to a
        Ja = np.stack([p[sel_a, 1] - m[1], -(p[sel_a, 0] - m[0]), np.ones(int(sel_a.sum()))], 1)
        cq = np.cross(n_pl, b.fine[sel_b] - m)
        Jb = np.stack([cq[:, 0], cq[:, 1], np.full(int(sel_b.sum()), -n_pl[2])], 1)
        J = np.concatenate([Ja, Jb])
        r = np.concatenate([rz[sel_a], rq[sel_b]])
        w = tukey(r, scale)
        Jw = J * w[:, None]
        damp = np.diag([1.0, 1.0, 0.0]) * w.sum() * config.rest_pivot_m**2
        x = np.linalg.solve(
            Jw.T @ J + H_pairs + damp + 1e-12 * np.eye(3), -Jw.T @ r - H_pairs @ x_total
        )
        x_total += x
        dR = small_rot(np.array([x[0], x[1], 0.0]))
        T = make_T(dR, m - dR @ m + x[2] * ez) @ T
        # shrink towards the spread of the resting points
        res = np.abs(r[w > 0])
        scale = max(0.003, min(scale, 3.0 * float(np.median(res)) + 0.001)) if len(res) else scale
        if np.linalg.norm(x) < 1e-6:
            break
    moved = score(T, a, b, config, h.source)
    if moved.views < h.views - config.polish_tol:
        return h
    f, r_ = overlap(a.fine, a.fine_n, b, T, config)
    log.debug("rest: %d points, %s", used, h.source)
    return Hypothesis(T, moved.violate, moved.agree, f, r_, h.source + "-rest", moved.colour)


_DOWN_COS = float(np.cos(np.radians(18.0)))


def _pair_stiffness(
    a: Prepared, b: Prepared, T_b_a: np.ndarray, m: np.ndarray, config: RegistrationConfig
) -> np.ndarray:
    """(3, 3) the point-to-plane pairs' normal matrix at T_b_a in the unknowns (w_x, w_y,
    t_z) of a motion about m (3,) in b's frame: a's fine points (the fine ICP's sample) with
    b's nearest within the ICP's final threshold whose normals agree, Tukey-weighted."""
    k = min(len(a.fine), config.icp_fine_points)
    sub = np.random.default_rng(2).choice(len(a.fine), k, replace=False)
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    ps, ns = a.fine[sub] @ R.T + t, a.fine_n[sub] @ R.T
    thr = config.icp_min_dist_m
    d, idx = b.tree_fine.query(ps, distance_upper_bound=thr)
    ok = np.isfinite(d)
    ok[ok] = np.einsum("ij,ij->i", ns[ok], b.fine_n[idx[ok]]) > config.icp_normal_cos
    nq = b.fine_n[idx[ok]]
    rp = np.einsum("ij,ij->i", ps[ok] - b.fine[idx[ok]], nq)
    c = np.cross(ps[ok] - m, nq)
    J = np.stack([c[:, 0], c[:, 1], nq[:, 2]], 1)
    return (J * tukey(rp, thr)[:, None]).T @ J


def best_run(v: np.ndarray, tol: float) -> tuple[int, int]:
    """(first, last) index of the run of consecutive values of (K,) v around its maximum that
    lie within tol of it."""
    i = int(np.argmax(v))
    ok = v >= v[i] - tol
    lo, hi = i, i
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(v) - 1 and ok[hi + 1]:
        hi += 1
    return lo, hi


def overlap(
    src: np.ndarray, src_n: np.ndarray, b: Prepared, T_b_a: np.ndarray, config: RegistrationConfig
) -> tuple[float, float]:
    """(fitness, inlier RMSE m) of src at T_b_a against b's fine cloud, with the fine ICP's
    final threshold and normal test, without moving it."""
    p = transform_points(T_b_a, src)
    d, idx = b.tree_fine.query(p, distance_upper_bound=config.icp_min_dist_m)
    ok = np.isfinite(d)
    ok[ok] = (
        np.einsum("ij,ij->i", src_n[ok] @ T_b_a[:3, :3].T, b.fine_n[idx[ok]])
        > config.icp_normal_cos
    )
    if not ok.any():
        return 0.0, float("nan")
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2)))


def _near_any(
    T: np.ndarray, kept: list[np.ndarray], center: np.ndarray, deg: float, m: float
) -> bool:
    """Whether T (4, 4) lies within `deg` degrees and `m` metres (how far the motion between
    them moves `center` (3,)) of any of `kept` (each (4, 4)). One batched test: register
    asks it of every start and answer against all kept so far."""
    if not kept:
        return False
    K = np.asarray(kept)
    Rk, tk = K[:, :3, :3], K[:, :3, 3]
    R, t = T[:3, :3], T[:3, 3]
    # D = inv(T_k) · T: rotation R_kᵀ R, and where it takes the centre
    cos = (np.einsum("kji,ji->k", Rk, R) - 1.0) / 2.0
    moved = np.einsum("kji,kj->ki", Rk, (R @ center + t)[None] - tk) - center
    near = (cos > np.cos(np.radians(deg))) & (np.linalg.norm(moved, axis=1) < m)
    return bool(near.any())


def register(
    a: Prepared, b: Prepared, config: RegistrationConfig = RegistrationConfig()
) -> Registration:
    """Register sequence a onto b (see the module doc)."""
    t0 = time.perf_counter()
    converged: list[np.ndarray] = []
    rng = np.random.default_rng(1)
    sub = rng.choice(len(a.coarse), min(len(a.coarse), config.icp_coarse_points), replace=False)
    starts: list[tuple[str, np.ndarray]] = []
    for source, T0 in hypotheses(a, b, config):
        # a start next to one already kept ends where that one does
        if not _near_any(T0, [Tk for _, Tk in starts], a.center, config.start_deg, config.start_m):
            starts.append((source, T0))
    Ts, fits, rmses = batch_icp(
        a.coarse[sub],
        a.coarse_n[sub],
        b.lookup_coarse,
        b.coarse,
        b.coarse_n,
        np.stack([T for _, T in starts]),
        config.icp_coarse_iters,
        2 * config.icp_max_dist_m,
        config.coarse_voxel_m,
        config.icp_normal_cos,
        config.plate,
        point_weight=config.icp_point_weight,
    )
    keep = []
    for i, T in enumerate(Ts):
        # many starts converge to one answer: score each answer once
        if not _near_any(T, converged, a.center, config.same_deg, config.same_m):
            converged.append(T)
            keep.append(i)
    scored = score_many(
        Ts[keep],
        a,
        b,
        config,
        [starts[i][0] for i in keep],
        [float(fits[i]) for i in keep],
        [float(rmses[i]) for i in keep],
    )
    scored.sort(key=lambda h: -h.score)
    apart = (config.distinct_deg, config.distinct_m)
    distinct: list[Hypothesis] = []
    for h in scored:
        if not _near_any(h.T_b_a, [k.T_b_a for k in distinct], a.center, *apart):
            distinct.append(h)
    # the fine ICP on the few best: a coarse runner-up can overtake once refined
    n = config.refine_best
    finals = sorted(
        (refine(a, b, h.T_b_a, config, h.source) for h in distinct[:n]), key=lambda h: -h.score
    )
    # the shifts by the views on those the polish could still make the best (it moves a
    # score by a few hundredths at most)
    finals = sorted(
        (
            polish(h, a, b, config) if h.score > finals[0].score - config.polish_margin else h
            for h in finals
        ),
        key=lambda h: -h.score,
    )
    if config.rest:
        finals = sorted((rest(h, a, b, config) for h in finals), key=lambda h: -h.score)
    out: list[Hypothesis] = []
    for h in finals + distinct[n:]:
        if not _near_any(h.T_b_a, [k.T_b_a for k in out], a.center, *apart):
            out.append(h)
    return Registration(out[0], tuple(out), time.perf_counter() - t0)
