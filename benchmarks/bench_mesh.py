"""The object's mesh (`enroll mesh`) against the simulated rig's true meshes.

    python benchmarks/bench_mesh.py [--objects epsom_salts,...] [--models PATH[:SCALE],...]
                                    [--views 20] [--sequences 3] [--root DIR] [--seed N]
                                    [--camera-distance M]

Per object: calibrate the mock rig (once per root), capture `--sequences` resting poses of
`--views` views at 640x480 (`enroll capture` on the mock rig, which also fuses the clouds; a
root given with --root keeps its captures for the next run), align them to the truth (the
simulator's placement, `enroll.align.truth.true_T_obj_plate`: the mesh alone is judged, not the
alignment), then build the mesh with the default MeshConfig and measure:

- accuracy (reconstruction -> truth) and completeness (truth -> reconstruction): median and 95th
  percentile in mm over 100k points sampled evenly on each surface; F-score at 1 mm;
- closed (watertight, consistently and outwardly wound), faces, the unseen fraction mesh.json
  records;
- colour: the mesh ray-cast at every 5th captured view's pose (open3d RaycastingScene), the
  median absolute RGB error against that view's colour image inside its mask, median over views;
- time and peak RSS of the build (the process's peak, which capturing before it may set: run
  with --root on captured objects to see the build's own).

--models PATH:SCALE simulates any mesh (scaled to metres; SXxSYxSZ along its axes), e.g.
pybullet's data (DEVELOPERS.md). Bars (issue 18): median <= 0.4 mm, p95 <= 1.2 mm (accuracy) /
1.5 mm (completeness), F >= 0.95, closed, colour <= 12, under 20 s and 2 GB.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

from enroll.align.truth import true_T_obj_plate
from enroll.capture.capture import CaptureConfig
from enroll.capture.session import run_capture
from enroll.clouds import Alignment
from enroll.dataset import ObjectDir, write_json
from enroll.devices.mock import DEMO_OBJECTS, demo_mesh
from enroll.mesh import build_mesh, read_mesh
from enroll.mesh.quality import compare_surfaces
from enroll.mesh.render import colour_error, render_view
from enroll.synth.source import load_source

sys.path.insert(0, str(Path(__file__).parent))
from bench_align import calibrated_jobs  # noqa: E402  (one set-up of the rig and the models)


def quiet(_msg: str) -> None:
    pass


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", default=",".join(DEMO_OBJECTS))
    ap.add_argument("--models", default="")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--camera-distance", type=float, default=None, metavar="M")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    tmp, root, rig, jobs = calibrated_jobs(args)
    print(f"{args.sequences} sequences x {args.views} views at 640x480 per object, true alignment")
    print(
        f"{'object':<18} {'acc med':>7} {'acc p95':>7} {'com med':>7} {'com p95':>7} {'F@1mm':>6} "
        f"{'closed':>6} {'faces':>6} {'unseen':>6} {'colour':>6} {'mesh s':>6} {'cpu s':>6} "
        f"{'RSS MB':>6}"
    )
    for name, model in jobs:
        obj = ObjectDir(root, name)
        if len(obj.sequences()) < args.sequences:
            run_capture(
                dataclasses.replace(rig, model=model),
                CaptureConfig(object=name, root=root, sequences=args.sequences, views=args.views),
                quiet,
            )
        align = Alignment({s.path.name: true_T_obj_plate(s) for s in obj.sequences()})
        write_json(obj.path / "alignment.json", align.to_json())
        c0, w0 = time.process_time(), time.perf_counter()
        rec = build_mesh(obj)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        mesh = read_mesh(obj)
        truth = demo_mesh(name) if model is None else trimesh.load(model, force="mesh")
        f = compare_surfaces(mesh, truth)
        errors = []
        for v in load_source(root, name).views[::5]:
            colour, _, mask = v.load()
            rendered = render_view(mesh, v.K, v.width, v.height, v.T_cam_obj)
            errors.append(colour_error(rendered, colour, mask))
        print(
            f"{name:<18} {f.accuracy_median_mm:7.2f} {f.accuracy_p95_mm:7.2f} "
            f"{f.completeness_median_mm:7.2f} {f.completeness_p95_mm:7.2f} {f.fscore:6.3f} "
            f"{'yes' if rec.closed else 'NO':>6} {rec.faces:6d} {rec.unseen_fraction:6.3f} "
            f"{np.nanmedian(errors):6.1f} {wall:6.1f} {cpu:6.1f} {peak_rss_mb():6.0f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
