"""Nearest neighbours of a fixed cloud looked up in a voxel grid: the hypotheses' short ICP
asks for tens of thousands of them per iteration, where a k-d tree's per-point cost (about a
microsecond) was three quarters of the whole registration's coarse stage."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy import ndimage


class NearestLookup(Protocol):
    """What the ICP asks of its target: `scipy.spatial.cKDTree.query`'s k=1 answer, (d (M,),
    idx (M,)) for queries (M, 3), d = inf and idx = the cloud's size where none lies within
    the bound. A k-d tree is one (exact); `NearestGrid` another (approximate, faster)."""

    def query(
        self, q: np.ndarray, distance_upper_bound: float = ...
    ) -> tuple[np.ndarray, np.ndarray]: ...


class NearestGrid:
    """For every cell of a grid around a cloud, a point of the occupied cell whose centre is
    nearest the cell's centre (an exact Euclidean distance transform of the occupied cells).

    `query(q, distance_upper_bound)` answers like `scipy.spatial.cKDTree.query` with k=1:
    (d (M,), idx (M,)), d = inf and idx = len(points) where no answer lies within the bound.
    The answer is approximate: at most two cell diagonals (2√3 · cell) farther than the true
    nearest (each of the query's and the answer's cells adds a diagonal); d is the exact
    distance to the point returned. Queries farther than `reach` from the cloud's box find
    nothing, as they would.

    points (N, 3) in any frame; cell and reach in its units (metres). The cell grows so the
    grid holds at most `max_cells` cells (a large object gets a coarser grid, not more
    memory).
    """

    def __init__(
        self, points: np.ndarray, cell: float, reach: float, max_cells: int = 1_000_000
    ) -> None:
        self.points = np.asarray(points, np.float64)
        lo = self.points.min(0) - reach
        size = self.points.max(0) + reach - lo
        cell = max(float(cell), float(np.prod(size) / max_cells) ** (1.0 / 3.0))
        shape = np.maximum(np.ceil(size / cell).astype(int), 1)
        cells = np.minimum(((self.points - lo) / cell).astype(np.intp), shape - 1)
        empty = np.ones(shape, bool)
        empty[tuple(cells.T)] = False
        owner = np.empty(shape, np.int32)
        owner[tuple(cells.T)] = np.arange(len(self.points), dtype=np.int32)
        # the occupied cell nearest each cell, then the point that cell holds (one of them)
        near = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
        self.nearest = owner[tuple(near)]
        self.lo, self.cell, self.shape = lo, cell, shape

    def query(
        self, q: np.ndarray, distance_upper_bound: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """(d (M,), idx (M,)) for queries q (M, 3): see the class doc."""
        c = np.floor((np.asarray(q, np.float64) - self.lo) / self.cell).astype(np.intp)
        inside = np.all((c >= 0) & (c < self.shape), axis=1)
        np.clip(c, 0, self.shape - 1, out=c)
        idx = self.nearest[c[:, 0], c[:, 1], c[:, 2]].astype(np.intp)
        d = np.linalg.norm(q - self.points[idx], axis=1)
        miss = ~inside | (d > distance_upper_bound)
        d[miss] = np.inf
        idx[miss] = len(self.points)
        return d, idx
