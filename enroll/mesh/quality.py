"""How close two surfaces are: accuracy, completeness and the F-score (the benchmark's and the
tests' figures; mesh.json's fit to the cloud uses the same distances)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh


def distances_to(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """(N,) metres from (N, 3) points to the surface of `mesh` (same frame)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


@dataclass(frozen=True)
class SurfaceFigures:
    """accuracy: reconstruction -> truth; completeness: truth -> reconstruction; millimetres.
    fscore: harmonic mean of the shares of each within `threshold_mm` of the other."""

    accuracy_median_mm: float
    accuracy_p95_mm: float
    completeness_median_mm: float
    completeness_p95_mm: float
    fscore: float
    threshold_mm: float


def compare_surfaces(
    recon: trimesh.Trimesh,
    truth: trimesh.Trimesh,
    samples: int = 100_000,
    threshold_mm: float = 1.0,
    seed: int = 0,
) -> SurfaceFigures:
    """Both meshes in one frame (metres); `samples` points drawn uniformly on each surface."""
    acc = distances_to(trimesh.sample.sample_surface(recon, samples, seed=seed)[0], truth) * 1e3
    comp = distances_to(trimesh.sample.sample_surface(truth, samples, seed=seed)[0], recon) * 1e3
    p = float(np.mean(acc <= threshold_mm))
    r = float(np.mean(comp <= threshold_mm))
    return SurfaceFigures(
        float(np.median(acc)),
        float(np.percentile(acc, 95)),
        float(np.median(comp)),
        float(np.percentile(comp, 95)),
        2 * p * r / (p + r) if p + r > 0 else 0.0,
        threshold_mm,
    )
