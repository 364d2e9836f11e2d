"""Alignment accuracy and speed on the simulated rig: `enroll align --auto` end to end.

    python benchmarks/bench_align.py [--objects epsom_salts,...] [--models PATH[:SCALE],...]
                                     [--symmetry NAME=SPEC ...] [--views 20] [--root DIR]
                                     [--repeat N] [--camera-distance M] [--seed N]

Per object: calibrate the mock rig (once per root), capture three resting poses (`enroll
capture` on the mock rig; --models simulates a textured mesh you did not design, scaled by
SCALE to metres, or by SXxSYxSZ along its axes; e.g. pybullet's data folder: `pip download
--no-deps pybullet` and unzip its pybullet_data/), then run the automatic alignment and
compare each sequence's pose relative to the reference with the simulator's truth, modulo the
object's true (geometric) symmetry: TRUE_SYMMETRY for the demo objects, `--symmetry
NAME=SPEC` for a mesh (SPEC as `enroll align --symmetry` takes it, in the mesh's own axes
about its surface centroid; a torus lying in its xz-plane: `torus_textured=y:continuous,x:2`),
none otherwise.
Columns: rotation error (deg), translation error at the object's centre (mm), margin to the
distinct runner-up, how far the surface moves off itself under the error (99th percentile
of each surface point's distance to the nearest surface point, mm: small when the error is a
turn the shape itself cannot tell from the truth, as for a near-symmetric mesh), the
symmetry detected, the loop (deg: the two sequences registered onto each other miss where
their poses put them by this much, modulo that symmetry; `enroll.align.auto.loop_closure`,
which the CLI warns of over LOOP_WARN_DEG); then Auto-align's time (wall and CPU, load and
save included), the registration's part of it (wall and CPU: features, hypotheses, scoring,
ICP of both sequences) and Refine (ICP)'s median time on one sequence (wall, and CPU in brackets:
on a shared machine the wall time also counts other processes). --repeat N runs the automatic
alignment N times per object and prints the fastest (the answers are the same every time; a
shared machine's noise only ever adds time). --camera-distance M stands the simulated camera M
metres from the point it looks at on the plate's axis, instead of 0.55 (a root is calibrated
once, with its first run's distance); --seed N simulates another rig and other placements.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from enroll.align.auto import run_auto
from enroll.align.registration import RegistrationConfig, prepare, refine
from enroll.align.truth import relative_error, true_T_obj_plate
from enroll.align.views import load_object
from enroll.calib.session import run_calibration
from enroll.capture.capture import CaptureConfig
from enroll.capture.session import run_capture
from enroll.dataset import ObjectDir
from enroll.devices.mock import DEMO_OBJECTS, demo_mesh
from enroll.devices.select import RigOptions
from enroll.geometry import inv_T, make_T
from enroll.symmetry import SymmetrySpec

# The true (geometric) symmetries, read off each object's construction in enroll/devices/mock/,
# about the mesh frame's axes through the mesh's centre: bodies of revolution about z whose
# profile is mirror-symmetric in z also flip about x; the sticky-note pad is a square slab
# (its print breaks that, but the registration is judged on shape). The rest have none.
TRUE_SYMMETRY = {
    "hand_weight": "z:continuous,x:2",
    "reynolds_wrap": "z:continuous,x:2",
    "sticky_notes": "z:4,x:2",
}


def quiet(_msg: str) -> None:
    pass


def scaled_model(spec: str, out_dir: Path) -> tuple[str, Path]:
    path_s, _, scale_s = spec.partition(":")
    path = Path(path_s)
    mesh = trimesh.load(path, force="mesh")
    if scale_s:
        # SCALE, or SXxSYxSZ along the mesh's axes (pybullet's jenga block is a unit cube
        # its URDF stretches)
        factors = [float(f) for f in scale_s.split("x")]
        if len(factors) not in (1, 3):
            raise SystemExit(f"--models {spec}: write PATH:SCALE or PATH:SXxSYxSZ")
        mesh.apply_transform(np.diag([*(factors * 3 if len(factors) == 1 else factors), 1.0]))
    out_dir.mkdir(parents=True, exist_ok=True)
    name = path.stem.replace(".", "_")
    dst = out_dir / f"{name}.glb"
    mesh.export(dst)
    return name, dst


def calibrated_jobs(args: argparse.Namespace):
    """(the temporary folder to keep alive, the root: --root or that folder, calibrated, the
    mock rig's options, [(name, model path or None for a demo object)]) from --objects and
    --models (scaled into <root>/models): the set-up bench_align and bench_mesh share."""
    tmp = tempfile.TemporaryDirectory()
    root = args.root or Path(tmp.name)
    rig = RigOptions(backend="mock", camera_distance=args.camera_distance, seed=args.seed)
    if not (root / "rig.json").exists():
        run_calibration(rig, root, quiet)
    jobs: list[tuple[str, Path | None]] = [(n, None) for n in args.objects.split(",") if n]
    for m in filter(None, args.models.split(",")):
        jobs.append(scaled_model(m, root / "models"))
    return tmp, root, rig, jobs


def surface_offset_mm(
    D: np.ndarray, surface: np.ndarray, tree: cKDTree, percentile: float = 99.0
) -> float:
    """How far (N, 3) surface samples moved by the error motion D (4, 4) lie from the surface
    (the same samples in `tree`): the given percentile of the nearest distances, mm."""
    d, _ = tree.query(surface @ D[:3, :3].T + D[:3, 3])
    return float(np.percentile(d, percentile) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", default=",".join(DEMO_OBJECTS))
    ap.add_argument("--models", default="")
    ap.add_argument("--symmetry", action="append", default=[], metavar="NAME=SPEC")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--camera-distance", type=float, default=None, metavar="M")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    true_symmetry = dict(TRUE_SYMMETRY)
    for item in args.symmetry:
        name, sep, spec = item.partition("=")
        if not sep:
            ap.error(f"--symmetry {item!r}: write NAME=SPEC, e.g. torus_textured=y:continuous,x:2")
        true_symmetry[name] = spec
    tmp, root, rig, jobs = calibrated_jobs(args)
    print(f"3 sequences x {args.views} views at 640x480 per object; errors relative to seq_000")
    print(
        f"{'object':<16} {'seq':<8} {'rot deg':>7} {'mm':>6} {'surf mm':>7} {'margin':>7}  "
        f"{'detected':<18} {'loop':>5} {'auto s':>6} {'cpu s':>6} {'reg s (cpu)':>11} "
        f"{'refine ms (cpu)':>15}"
    )
    worst_rot, worst_mm = 0.0, 0.0
    for name, model in jobs:
        obj = ObjectDir(root, name)
        if len(obj.sequences()) < 3:
            run_capture(
                dataclasses.replace(rig, model=model),
                CaptureConfig(object=name, root=root, sequences=3, views=args.views),
                quiet,
            )
        runs = []
        for _ in range(max(1, args.repeat)):
            c0, w0 = time.process_time(), time.perf_counter()
            r = run_auto(obj)
            runs.append((time.perf_counter() - w0, time.process_time() - c0, r))
        wall, cpu = min(w for w, _, _ in runs), min(c for _, c, _ in runs)
        r = min(runs, key=lambda x: x[2].register_seconds)[2]
        sym = SymmetrySpec.parse(true_symmetry.get(name, "none"))
        mesh = demo_mesh(name) if model is None else trimesh.load(model, force="mesh")
        # the surface's centroid (samples even by area), about which a symmetric mesh is
        # symmetric: the vertices' mean is not (a tessellation is denser where it curves)
        samples = trimesh.sample.sample_surface(mesh, 20000, seed=0)[0]
        center = samples.mean(0)
        surface = samples - center
        tree = cKDTree(surface)
        # judged in the mesh frame moved to the mesh's centre, about whose axes it is symmetric
        truth = {
            s.path.name: make_T(np.eye(3), -center) @ true_T_obj_plate(s) for s in obj.sequences()
        }
        center = np.zeros(3)
        T = r.state.T_obj_plate()
        ref = r.state.reference
        # Refine (ICP) as the app runs it: the second sequence from where Auto-align left it
        data = load_object(obj)
        P = {d.name: prepare(d, RegistrationConfig()) for d in data}
        other = next(n for n in T if n != ref)
        times, cpu_times = [], []
        for _ in range(5 * max(1, args.repeat)):
            t, tc = time.perf_counter(), time.process_time()
            refine(P[other], P[ref], r.state.T_ref(other))
            times.append(time.perf_counter() - t)
            cpu_times.append(time.process_time() - tc)
        first = True
        for n in T:
            if n == ref:
                continue
            T_ref_n = inv_T(T[ref]) @ T[n]
            e = relative_error(T_ref_n, truth[ref], truth[n], sym, center)
            surf = surface_offset_mm(truth[ref] @ T_ref_n @ inv_T(truth[n]), surface, tree)
            worst_rot, worst_mm = max(worst_rot, e.rot_deg), max(worst_mm, e.trans_mm)
            extra = (
                f"{r.state.snapshot.symmetry.describe():<18} "
                f"{max((lp.deg for lp in r.loops), default=0.0):>5.2f} {wall:>6.2f} {cpu:>6.2f} "
                f"{r.register_seconds:>4.2f} ({r.register_cpu_seconds:.2f}) "
                f"{np.median(times) * 1e3:>5.0f} ({np.median(cpu_times) * 1e3:.0f})"
                if first
                else ""
            )
            print(
                f"{name if first else '':<16} {n:<8} {e.rot_deg:>7.2f} {e.trans_mm:>6.2f} {surf:>7.1f} "
                f"{r.state.snapshot.fits[n].margin:>7.3f}  {extra}"
            )
            first = False
    print(f"worst: {worst_rot:.2f} deg, {worst_mm:.2f} mm (bar: 2 deg, 3 mm)")
    tmp.cleanup()


if __name__ == "__main__":
    main()
