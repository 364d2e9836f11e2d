"""The voxel-grid nearest neighbours the hypotheses' short ICP uses instead of a k-d tree."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from enroll.align.grid import NearestGrid


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 400),
    cell=st.floats(0.001, 0.004),
    bound=st.floats(0.001, 0.03),
)
def test_answers_like_a_kd_tree_within_a_cell_diagonal(
    seed: int, n: int, cell: float, bound: float
) -> None:
    """Every answer is a cloud point at its exact distance, no nearer than the true nearest
    and at most two cell diagonals farther; where the true nearest lies within the bound less
    that slack, an answer is found; none lies beyond the bound, and a miss reads as a k-d
    tree's does (inf, len(points))."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.05, 0.05, (n, 3)) * rng.uniform(0.05, 1.0, 3)  # flat ones too
    reach = 0.03
    grid = NearestGrid(pts, cell, reach)
    q = rng.uniform(-0.09, 0.09, (500, 3))
    d, idx = grid.query(q, distance_upper_bound=bound)
    d_true, _ = cKDTree(pts).query(q)
    hit = np.isfinite(d)
    assert np.all(idx[~hit] == n)
    assert np.all(d[hit] <= bound)
    assert np.allclose(d[hit], np.linalg.norm(q[hit] - pts[idx[hit]], axis=1))
    assert np.all(d[hit] >= d_true[hit] - 1e-12)
    slack = 2.0 * np.sqrt(3.0) * grid.cell
    assert np.all(d[hit] <= d_true[hit] + slack + 1e-12)
    sure = d_true + slack < min(bound, reach)
    assert np.all(hit[sure])
    # farther than `reach` from the cloud's box: nothing, whatever the bound
    far = pts.max(0) + reach + rng.uniform(0.001, 0.05, (50, 3))
    assert np.all(grid.query(far, distance_upper_bound=1.0)[1] == n)


def test_a_large_cloud_gets_a_coarser_grid_not_more_cells() -> None:
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 3))
    grid = NearestGrid(pts, 0.0015, 0.016, max_cells=200_000)
    assert np.prod(grid.shape) <= 200_000 * 1.05
    assert grid.cell > 0.0015
    # a point shares its cell with others: it finds one of them, within the slack
    d, idx = grid.query(pts, distance_upper_bound=1.0)
    assert np.all(d <= 2.0 * np.sqrt(3.0) * grid.cell)
