"""Per-sequence cloud accuracy and speed on the simulated rig, end to end.

    python benchmarks/bench_clouds.py [--views 20] [--objects epsom_salts,...]

Per demo object: calibrate the rig (board), capture one sequence with that rig.json's
T_cam_table (as `enroll capture` does), fuse the sequence cloud, and measure its distance to the
true mesh (open3d RaycastingScene.compute_distance; the mesh placed in the plate frame by the
simulator's T_cam_obj). "calib" uses the calibrated T_cam_table, "truth" the simulator's (the
cloud alone). The floor is reading the sequence's images from disk; the ratio is the cloud's
cost over it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from enroll.calib import CalibConfig, calibrate
from enroll.capture.capture import CaptureConfig, capture_object
from enroll.clouds import sequence_cloud
from enroll.dataset import ObjectDir, SequenceDir
from enroll.devices.mock import DEMO_OBJECTS, MockRigConfig, demo_mesh, make_mock_rig
from enroll.geometry import T_cam_plate, inv_T
from enroll.scoring import surface_distances


def mesh_in_plate(seq: SequenceDir, T_cam_table: np.ndarray, angle_key: str) -> np.ndarray:
    """T_plate_mesh from view 0 (the plate frame that T_cam_table and the angles define)."""
    gt = seq.load_ground_truth()
    assert gt is not None
    rec = seq.record()
    v0 = gt["views"][0]
    angle = v0["angle_rad_true"] if angle_key == "true" else rec.views[0].angle_rad
    return inv_T(T_cam_plate(T_cam_table, angle)) @ np.array(v0["T_cam_obj"])


def read_floor(seq: SequenceDir) -> float:
    t0 = time.perf_counter()
    for v in seq.record().views:
        seq.load_color(v), seq.load_depth(v), seq.load_mask(v)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--objects", default=",".join(DEMO_OBJECTS))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"one sequence of {args.views} views per object at 640x480, voxel 2 mm")
    print(
        f"{'object':<14} {'T':<5} {'median mm':>9} {'p90 mm':>7} {'points':>7} "
        f"{'cloud s':>7} {'floor s':>7} {'ratio':>5}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.objects.split(","):
            rig = make_mock_rig(MockRigConfig(seed=args.seed, object=name))
            with rig:
                calib = calibrate(rig, CalibConfig())
                T_true = rig.camera.ground_truth().T_cam_table  # type: ignore[attr-defined]
                capture_object(
                    rig,
                    CaptureConfig(
                        object=name,
                        root=Path(tmp),
                        sequences=1,
                        views=args.views,
                        T_cam_table=calib.T_cam_table,
                    ),
                )
            seq = ObjectDir(Path(tmp), name).sequence(0)
            floor = min(read_floor(seq) for _ in range(2))
            for label, T, key in (
                ("calib", calib.T_cam_table_array, "measured"),
                ("truth", T_true, "true"),
            ):
                t0 = time.perf_counter()
                cloud = sequence_cloud(seq, T)
                dt = time.perf_counter() - t0
                p = np.asarray(cloud.points)
                d = surface_distances(p, demo_mesh(name), mesh_in_plate(seq, T, key)) * 1000.0
                print(
                    f"{name:<14} {label:<5} {np.median(d):9.2f} {np.percentile(d, 90):7.2f} "
                    f"{len(p):7d} {dt:7.2f} {floor:7.2f} {dt / floor:5.2f}"
                )


if __name__ == "__main__":
    main()
