"""Proposing an object's symmetries from its merged model: register the model against itself
under candidate rotations about its principal axes and report the residual of each.

A candidate is an n-fold turn (n = 2..6) about a principal axis through the model's centre,
or a continuous axis (several turns by angles that no small n-fold group contains all pass).
A scan's principal axes are only roughly its symmetry axes, so each axis is first refined by
registering the model turned 180° about it onto itself. A candidate passes when the turned
model lies on the model (trimmed point-to-plane residual within `max_residual_m`, hardly any
point off the surface) and keeps its print (chromaticity matches where the points land).

With the views (`refuted`), a turned point that lands off the model counts only where the
views say there is nothing (they saw through the place, or it lies outside the object's
masks, by the same vote over views that scores a registration): a scan's holes (a shiny foil
roll measured on a third of its pixels) and a curved surface's limb, where a view or two of
sixty see the background a pixel past the edge, do not; a handle turned into the air does.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from enroll.align.icp import robust_icp
from enroll.align.registration import chroma, chroma_match
from enroll.geometry import make_T, rot_axis, rotation_angle, transform_points
from enroll.symmetry import SymmetrySpec

ORDERS = (2, 3, 4, 5, 6)
OFF_SURFACE_M = 0.003  # beyond the sampling grid's reach (the model is on a 3 mm grid)
# turns no n-fold group with n <= 6 holds all of (so passing them all means continuous)
CONTINUOUS_TEST_DEG = (37.0, 97.0, 151.0)


@dataclass(frozen=True)
class DetectConfig:
    """max_residual_m: trimmed point-to-plane residual a turn may leave. max_off_surface: share
    of points it may move farther than OFF_SURFACE_M off the model, without the views: a
    scan's rims and holes leave some off under a true symmetry, while a mug's handle (about
    6 % of its surface) must break the turns about its axis. max_refuted: the same share,
    with the views, of points that land off the model where the views refute a surface.

    Measured on this project's mock captures (3 sequences x 20 views of the 7 demo objects
    and of 14 meshes not designed here): under true symmetries the off share reached 7.8 %
    (the foil roll: its shiny scan has holes, and a few views of sixty see the background a
    pixel past its limb) and 25 % (a sphere), the refuted share 0.6 % (a domino); a lumpy
    mesh's near-symmetry (a half-turn moving its surface 5.5 mm at the 90th percentile) left
    7.6 % off and 1.8 % refuted. The views cannot refute what lies within their masks' slack
    (`EvidenceConfig.mask_margin_px`) and under `free_tol_m`: a 1 cm plate whose outline a
    half-turn moves 3-6 mm passes (0.3 % refuted, 8.9 % off).
    """

    max_residual_m: float = 0.0008
    max_off_surface: float = 0.05
    max_refuted: float = 0.01
    refine_iters: int = 20
    colour_keep: float = 0.8
    points: int = 3000


@dataclass(frozen=True)
class Candidate:
    """One tested turn: `axis` (3,) in the model's frame, `kind` 'continuous' or n, the
    residual (trimmed mean distance, metres) and whether it passed."""

    axis: tuple[float, float, float]
    kind: str
    residual_m: float
    passed: bool


@dataclass(frozen=True)
class Detection:
    """What `detect` found, in the frame of the points given. center (3,): the middle of the
    model's box along its principal axes; axes (3, 3) columns: those axes, reordered so that z
    is the symmetry axis. `spec` is expressed in the frame they make (`T_points_obj`, the
    proposed object frame). candidates: every test, for the panel."""

    center: np.ndarray
    axes: np.ndarray
    candidates: tuple[Candidate, ...]
    spec: SymmetrySpec

    @property
    def T_points_obj(self) -> np.ndarray:
        """(4, 4): the proposed object frame (centre, axes as x y z) in the points' frame."""
        return make_T(self.axes, self.center)


Refuted = Callable[[np.ndarray], np.ndarray]


class _Model:
    """The whole model as the target: a k-d tree with its points, normals and colours, and
    where the views say there is nothing (`detect`'s `refuted`, or None)."""

    def __init__(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        colors: np.ndarray | None,
        refuted: Refuted | None = None,
    ) -> None:
        self.tree = cKDTree(points)
        self.points = points
        self.normals = normals
        self.colors = colors
        self.refuted = refuted


def _colour_match(T: np.ndarray, p: np.ndarray, rgb: np.ndarray, model: _Model) -> float:
    """Share of turned points whose colour matches the model's where they land (a printed
    label breaks a shape's symmetry: a turn that fits the shape but not the print is none)."""
    _, idx = model.tree.query(transform_points(T, p))
    # chromaticity: each side of the model was lit differently in its own sequence
    return float(np.mean(chroma_match(chroma(rgb), chroma(model.colors[idx]), 0.06)))


def _residual(T: np.ndarray, p: np.ndarray, model: _Model) -> tuple[float, float]:
    """(trimmed mean point-to-plane distance (m), share of points off the surface) of points p
    moved by T against the model.

    Point-to-plane, as the model's sampling grid alone gives point-to-point distances a floor
    of a third of a voxel; trimmed, as a scan's rim and holes are not symmetric. But a turn
    can move points off the surface within its plane (a square's corner turned 37° past the
    edge stays in the top face's plane): the share of points farther than OFF_SURFACE_M from
    any model point catches that (with the views, only where they refute a surface).
    """
    q = transform_points(T, p)
    d_pp, idx = model.tree.query(q)
    d = np.abs(np.einsum("ij,ij->i", q - model.points[idx], model.normals[idx]))
    d = np.sort(d)[: int(0.9 * len(d))]
    off = d_pp > OFF_SURFACE_M
    if model.refuted is not None and off.any():
        off[off] = model.refuted(q[off])
    return float(d.mean()), float(np.mean(off))


def _test(
    turn: np.ndarray,
    c: np.ndarray,
    p: np.ndarray,
    tree: _Model,
    config: DetectConfig,
    rgb: np.ndarray | None = None,
    base: float = 1.0,
) -> tuple[float, bool]:
    """(residual m, passed) of the model turned by `turn` (3, 3) about the point c (3,)."""
    T0 = make_T(turn, c - turn @ c)
    r, off = _residual(T0, p, tree)
    limit = config.max_off_surface if tree.refuted is None else config.max_refuted
    ok = r <= config.max_residual_m and off <= limit
    if ok and rgb is not None and tree.colors is not None:
        ok = _colour_match(T0, p, rgb, tree) >= config.colour_keep * base
    return r, bool(ok)


def _refine_axis(
    a: np.ndarray, c: np.ndarray, p: np.ndarray, n: np.ndarray, model: _Model, config: DetectConfig
) -> tuple[np.ndarray, np.ndarray]:
    """A principal axis of a scan is only roughly its symmetry axis (a missing patch shifts
    the centroid and tilts the axes): register the model turned 180° about (a, c) onto
    itself; when that lands on another half-turn about a nearby axis, take that axis and a
    point on it. Otherwise (a, c) as given."""
    F = rot_axis(a, np.pi)
    T, _, _ = robust_icp(
        p,
        n,
        model.tree,
        model.points,
        model.normals,
        make_T(F, c - F @ c),
        config.refine_iters,
        0.006,
        0.0015,
        0.5,
    )
    R, t = T[:3, :3], T[:3, 3]
    if abs(np.degrees(rotation_angle(R)) - 180.0) > 10.0:
        return a, c
    # a half-turn's axis: the eigenvector of R with eigenvalue 1
    w, V = np.linalg.eigh(0.5 * (R + R.T))
    axis = V[:, int(np.argmax(w))]
    axis = axis if axis @ a >= 0 else -axis
    if np.degrees(np.arccos(np.clip(axis @ a, -1, 1))) > 15.0:
        return a, c
    # the point on the axis nearest c: (I - R) x = t, least squares, then projected
    x = np.linalg.lstsq(np.eye(3) - R, t, rcond=None)[0]
    x = x + axis * float((c - x) @ axis)
    return axis, x


def principal_frame(
    points: np.ndarray, up: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), axes (3, 3) right-handed columns, largest spread first) of (N, 3) points.
    With `up` (3,), each axis is signed to point along it where it can."""
    c = points.mean(0)
    _, U = np.linalg.eigh(np.cov((points - c).T))
    U = U[:, ::-1].copy()
    if up is not None:
        for k in range(3):
            if U[:, k] @ up < 0:
                U[:, k] = -U[:, k]
    if np.linalg.det(U) < 0:
        U[:, 1] = -U[:, 1]
    return c, U


def detect(
    points: np.ndarray,
    normals: np.ndarray,
    config: DetectConfig = DetectConfig(),
    up: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    refuted: Refuted | None = None,
) -> Detection:
    """Symmetries of a merged model (N, 3) points with outward normals (N, 3). refuted: the
    views' say, (M, 3) points (the model's frame) -> (M,) bool, True where the views say there
    is no surface (`evidence.refuted`).

    The returned frame has z along the symmetry axis found (continuous first, then the highest
    order); without one, z is the principal axis nearest `up` (the reference plate's z).
    """
    rng = np.random.default_rng(0)
    pick = rng.choice(len(points), min(config.points, len(points)), replace=False)
    p, n = points[pick], normals[pick]
    tree = _Model(points, normals, colors, refuted)
    rgb = None if colors is None else colors[pick]
    # the colour match of the model with itself one voxel off: what a true symmetry keeps
    base = 1.0
    if rgb is not None:
        base = _colour_match(make_T(np.eye(3), [0.0015, 0.0015, 0.0]), p, rgb, tree)
    c, U = principal_frame(p, up)
    # turn about the box's centre, not the centroid: a scan samples its sides unevenly (a foil
    # roll's shiny body is measured on a third of its pixels), which moves the centroid along
    # an axis the turned model cannot pull back (a cylinder slides along its own axis)
    lo, hi = np.percentile((p - c) @ U, [0.5, 99.5], axis=0)
    c = c + U @ (0.5 * (lo + hi))

    def test_axis(k: int) -> tuple[list[Candidate], list[tuple[int, str]]]:
        """The candidates about principal axis k, and those that passed as (k, kind)."""
        a, ck = _refine_axis(U[:, k], c, p, n, tree, config)
        cont, worst = True, 0.0
        for deg in CONTINUOUS_TEST_DEG:
            r, ok = _test(rot_axis(a, np.radians(deg)), ck, p, tree, config, rgb, base)
            cont &= ok
            worst = max(worst, r)
            if not ok:
                break
        cands = [Candidate(tuple(float(x) for x in a), "continuous", worst, cont)]
        found = [(k, "continuous")] if cont else []
        for order in ORDERS:
            r, ok = _test(rot_axis(a, 2 * np.pi / order), ck, p, tree, config, rgb, base)
            cands.append(Candidate(tuple(float(x) for x in a), str(order), r, ok))
            if ok and not cont:
                found.append((k, str(order)))
        return cands, found

    # the three axes in two threads: the k-d tree queries and the ICP's arithmetic release
    # the GIL (the detection took a fifth of `enroll align --auto`)
    with ThreadPoolExecutor(max_workers=2) as pool:
        per_axis = list(pool.map(test_axis, range(3)))
    cands = [cand for cs, _ in per_axis for cand in cs]
    found = [f for _, fs in per_axis for f in fs]

    # the object frame: z along the strongest axis
    def strength(f: tuple[int, str]) -> int:
        return 1000 if f[1] == "continuous" else int(f[1])

    if found:
        zk = max(found, key=strength)[0]
    elif up is not None:
        zk = int(np.argmax(np.abs(U.T @ up)))
    else:
        zk = 2
    order_axes = [k for k in range(3) if k != zk] + [zk]
    F = U[:, order_axes]
    if np.linalg.det(F) < 0:
        F[:, 0] = -F[:, 0]
    if up is not None and F[:, 2] @ up < 0:
        F[:, 2], F[:, 0] = -F[:, 2], -F[:, 0]
    # the spec in that frame: axis k of U is column order_axes.index(k) of F
    cont_axes, gens = [], []
    best_per_axis: dict[int, str] = {}
    for k, kind in found:
        if kind == "continuous":
            best_per_axis[k] = kind
        elif best_per_axis.get(k) != "continuous":
            prev = best_per_axis.get(k)
            if prev is None or int(kind) > int(prev):
                best_per_axis[k] = kind
    has_cont = any(kind == "continuous" for kind in best_per_axis.values())
    for k, kind in sorted(best_per_axis.items(), key=lambda kv: order_axes.index(kv[0])):
        e = np.eye(3)[order_axes.index(k)]
        if kind == "continuous":
            cont_axes.append(e)
        elif has_cont and gens:
            continue  # with a continuous axis one perpendicular flip makes the others
        else:
            gens.append(rot_axis(e, 2 * np.pi / int(kind)))
    if len(cont_axes) > 1:  # a sphere-like blob: keep the frame's z only
        cont_axes = [np.eye(3)[2]]
    spec = SymmetrySpec.from_generators(cont_axes, gens)
    return Detection(c, F, tuple(cands), spec)
