"""`enroll export bop`: an enrolled object as a BOP-format dataset (bop_toolkit's
docs/bop_datasets_format.md, the JSON edition), so BOP-reading trainers take it as it is.

    <out>/
      camera.json                    cx, cy, fx, fy, width, height, depth_scale (of the capture)
      models/obj_OOOOOO.ply          the object's mesh (enroll mesh), millimetres (ASCII PLY:
                                     x y z nx ny nz rgb per vertex, triangles)
      models/models_info.json        {"O": {diameter, min_x.., size_x.., symmetries_*}}
      models_eval/obj_OOOOOO.ply     the same mesh (BOP's evaluation models)
      train_real/SSSSSS/             one scene per captured sequence (real images)
      train_composite/SSSSSS/        the composite scenes (with --scenes / <obj>_scenes shards)
        scene_camera.json            {"IMID": {"cam_K": 9 row-major, "depth_scale": mm per unit}}
        scene_gt.json                {"IMID": [{"cam_R_m2c": 9 row-major, "cam_t_m2c": 3 mm, "obj_id"}]}
        scene_gt_info.json           {"IMID": [{"bbox_obj", "bbox_visib" [x, y, w, h],
                                       "px_count_all", "px_count_valid", "px_count_visib",
                                       "visib_fract"}]}
        rgb/IMID.png  depth/IMID.png  mask/IMID_GTID.png  mask_visib/IMID_GTID.png

The mesh must be current (built from the present alignment and captures): a missing or stale
one is built first (`enroll.mesh.build_mesh`, into the object's folder). In the captured scenes
`mask/` is the mesh's full silhouette ray-cast at the view's pose (amodal, as bop_toolkit renders
it) and `mask_visib/` the capture's own mask (the part the camera saw).
Image and ground-truth ids are 6-digit; GTID is the instance's index in scene_gt.json's list.
The model frame is the alignment's object frame (the poses are in it), not BOP's bounding-box
centre. In the composite scenes `mask/` is each pasted object's full silhouette as the shard keeps
it (`obj_mask`: the cut-out as pasted, before later objects cover it), so bbox_obj, px_count_all
and px_count_valid come from it as bop_toolkit computes them from a rendered model.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import atomic_path

log = logging.getLogger(__name__)

REAL_SPLIT = "train_real"
COMPOSITE_SPLIT = "train_composite"


@dataclass(frozen=True)
class BopResult:
    path: Path
    obj_id: int
    scenes: int
    images: int
    instances: int


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # bop_toolkit's inout.save_json writes keys sorted; numbers as plain JSON numbers
    path.write_text(json.dumps(data, indent=2, sort_keys=True))


def _png(path: Path, img: np.ndarray) -> None:
    from enroll.dataset import write_png

    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, img)


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the mask's set pixels (bop_toolkit's calc_binary_mask_bbox);
    [-1, -1, -1, -1] for an empty mask (as bop_toolkit writes it)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1]


def write_ply_mm(
    path: Path,
    points_m: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    faces: np.ndarray | None = None,
) -> None:
    """ASCII PLY in millimetres with normals, uchar colours and (F, 3) triangles (what
    bop_toolkit's inout.load_ply reads). points_m, normals: (N, 3); colors: (N, 3) in [0, 1]."""
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(points_m)
    tri = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces, np.int64)
    head = (
        "ply\nformat ascii 1.0\ncomment enroll object model, millimetres\n"
        f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(tri)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rgb = np.clip(np.round(colors * 255), 0, 255).astype(int)
    rows = [
        f"{p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {q[0]:.5f} {q[1]:.5f} {q[2]:.5f} {c[0]} {c[1]} {c[2]}"
        for p, q, c in zip(points_m * 1000.0, normals, rgb)
    ]
    rows += [f"3 {a} {b} {c}" for a, b, c in tri.tolist()]
    with atomic_path(path) as tmp:
        tmp.write_text(head + "\n".join(rows) + ("\n" if rows else ""))


def models_info(points_mm: np.ndarray, spec) -> dict:
    """One models_info.json entry: diameter, the 3-D bounding box (min_*, size_*), and the
    symmetries (discrete: row-major 4x4 flattened, mm; continuous: axis and offset, mm)."""
    from enroll.metrics import diameter

    lo = points_mm.min(0)
    size = points_mm.max(0) - lo
    info = {
        "diameter": diameter(points_mm),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(size[0]),
        "size_y": float(size[1]),
        "size_z": float(size[2]),
    }
    discrete = []
    for R in spec.discrete:
        T = np.eye(4)
        T[:3, :3] = np.asarray(R, np.float64)
        discrete.append([float(v) for v in T.reshape(-1)])  # rotations about the origin: t = 0
    if discrete:
        info["symmetries_discrete"] = discrete
    if spec.continuous:
        info["symmetries_continuous"] = [
            {"axis": [float(v) for v in a], "offset": [0.0, 0.0, 0.0]} for a in spec.continuous
        ]
    return info


def _gt(T_cam_obj: np.ndarray, obj_id: int) -> dict:
    T = np.asarray(T_cam_obj, np.float64)
    return {
        "cam_R_m2c": [float(v) for v in T[:3, :3].reshape(-1)],
        "cam_t_m2c": [float(v) * 1000.0 for v in T[:3, 3]],
        "obj_id": int(obj_id),
    }


def _info(mask_all: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray) -> dict:
    """One scene_gt_info entry from the object's full and visible masks (H, W) bool and the
    scene's depth (H, W), as bop_toolkit's calc_gt_info computes it."""
    all_count = int(mask_all.sum())
    visib = int(mask_visib.sum())
    return {
        "bbox_obj": bbox_xywh(mask_all),
        "bbox_visib": bbox_xywh(mask_visib),
        "px_count_all": all_count,
        "px_count_valid": int((mask_all & (depth > 0)).sum()),
        "px_count_visib": visib,
        "visib_fract": float(visib / all_count) if all_count else 0.0,
    }


def _camera_entry(K: np.ndarray, depth_scale_m: float) -> dict:
    return {
        "cam_K": [float(v) for v in np.asarray(K, np.float64).reshape(-1)],
        "depth_scale": float(depth_scale_m) * 1000.0,  # BOP: depth image × this = millimetres
    }


def export_bop(
    root: Path,
    name: str,
    out: Path,
    scenes: Path | None = None,
    overwrite: bool = False,
) -> BopResult:
    """Write the BOP dataset of object `name` under `out` (see the module doc). scenes: a
    segmentation shard folder (default <root>/shards/<name>_scenes when it exists)."""
    from enroll.align.state import ALIGNMENT_FILE, read_alignment_file
    from enroll.dataset import ObjectDir
    from enroll.synth.source import load_source

    obj = ObjectDir(root, name)
    src = load_source(root, name)  # refuses what is not enrolled, calibrated and aligned
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise InvalidInputError(f"{out} is not empty: --overwrite to replace it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    obj_id = src.class_id

    spec = read_alignment_file(obj.path / ALIGNMENT_FILE).symmetry
    mesh = _write_models(obj, out, obj_id, spec)

    v0 = src.views[0]
    K0 = v0.K
    _write_json(
        out / "camera.json",
        {
            "cx": float(K0[0, 2]),
            "cy": float(K0[1, 2]),
            "fx": float(K0[0, 0]),
            "fy": float(K0[1, 1]),
            "width": int(v0.width),
            "height": int(v0.height),
            "depth_scale": float(v0.depth_scale) * 1000.0,
        },
    )

    n_scenes = n_images = n_inst = 0
    # captured sequences: one scene each, the object alone on the plate
    seqs = sorted({v.sequence for v in src.views})
    for s in seqs:
        d = out / REAL_SPLIT / f"{s:06d}"
        cams, gts, infos = {}, {}, {}
        for im, v in enumerate(x for x in src.views if x.sequence == s):
            color, depth, mask = v.load()
            _png(d / "rgb" / f"{im:06d}.png", color)
            _png(d / "depth" / f"{im:06d}.png", depth)
            m = mask.astype(bool)
            full = _amodal_mask(mesh, v)
            _png(d / "mask" / f"{im:06d}_{0:06d}.png", full.astype(np.uint8) * 255)
            _png(d / "mask_visib" / f"{im:06d}_{0:06d}.png", m.astype(np.uint8) * 255)
            cams[str(im)] = _camera_entry(v.K, v.depth_scale)
            gts[str(im)] = [_gt(v.T_cam_obj, obj_id)]
            infos[str(im)] = [_info(m, m, depth)]
            n_images += 1
            n_inst += 1
        _write_json(d / "scene_camera.json", cams)
        _write_json(d / "scene_gt.json", gts)
        _write_json(d / "scene_gt_info.json", infos)
        n_scenes += 1

    # composite scenes: every pasted instance of this object with its exact pose
    folder = scenes if scenes is not None else root / "shards" / f"{name}_scenes"
    if (folder / "manifest.json").exists():
        n_scenes, n_images, n_inst = _export_scenes(
            folder, out / COMPOSITE_SPLIT, obj_id, (n_scenes, n_images, n_inst)
        )
    elif scenes is not None:
        raise StorageError(f"{folder} holds no finished scene shards (no manifest.json)")
    log.info("BOP export of %s in %s", name, out)
    return BopResult(out, obj_id, n_scenes, n_images, n_inst)


def _current_mesh(obj):
    """The object's mesh (trimesh, object frame, metres), built first if missing or stale."""
    from enroll.mesh import CURRENT, build_mesh, mesh_status, read_mesh

    state = mesh_status(obj)
    if state != CURRENT:
        log.warning("the mesh of %s is %s: building it (enroll mesh)", obj.name, state)
        build_mesh(obj)
    return read_mesh(obj)


def _write_models(obj, out: Path, obj_id: int, spec):
    """models/obj_OOOOOO.ply (the mesh in millimetres, vertex colours and normals, triangles),
    models_eval/ the same, and models_info.json from it. Returns the mesh (metres)."""
    mesh = _current_mesh(obj)
    pts = np.asarray(mesh.vertices, np.float64)
    colours = np.asarray(mesh.visual.vertex_colors, np.float64)[:, :3] / 255.0
    for folder in ("models", "models_eval"):
        ply = out / folder / f"obj_{obj_id:06d}.ply"
        write_ply_mm(ply, pts, np.asarray(mesh.vertex_normals), colours, mesh.faces)
    _write_json(out / "models" / "models_info.json", {str(obj_id): models_info(pts * 1000, spec)})
    return mesh


def _amodal_mask(mesh, view) -> np.ndarray:
    """(H, W) bool: the mesh's full silhouette at a captured view's pose (its T_cam_obj)."""
    from enroll.mesh.render import render_view

    return render_view(mesh, view.K, view.width, view.height, view.T_cam_obj).hit


def _export_scenes(folder: Path, split_dir: Path, obj_id: int, counts):
    """All scenes of the shard folder (train and val) as one BOP scene, 000000."""
    from enroll.shards import SegScenes

    n_scenes, n_images, n_inst = counts
    d = split_dir / f"{0:06d}"
    cams, gts, infos = {}, {}, {}
    scale_m = None
    im = 0
    for split in ("train", "val"):
        ds = SegScenes(folder, split)
        if len(ds) and scale_m is None:
            scale_m = float(ds.attrs(0).get("depth_scale", 0.000125))
        for i in range(len(ds)):
            s = ds[i]
            K = np.asarray(s["K"], np.float64)
            _png(d / "rgb" / f"{im:06d}.png", s["rgb"])
            _png(d / "depth" / f"{im:06d}.png", s["depth"])
            cams[str(im)] = _camera_entry(K, scale_m)
            g_list, i_list = [], []
            for j in range(int(s["obj_count"])):
                if int(s["obj_class"][j]) != obj_id:
                    continue  # another enrolled object: unannotated here
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = s["obj_R"][j], s["obj_t"][j]
                full = s["obj_mask"][j] > 0
                visib = s["instance"] == int(s["obj_instance"][j])
                gt_id = len(g_list)
                _png(d / "mask" / f"{im:06d}_{gt_id:06d}.png", full.astype(np.uint8) * 255)
                _png(d / "mask_visib" / f"{im:06d}_{gt_id:06d}.png", visib.astype(np.uint8) * 255)
                g_list.append(_gt(T, obj_id))
                i_list.append(_info(full, visib, s["depth"]))
                n_inst += 1
            gts[str(im)], infos[str(im)] = g_list, i_list
            im += 1
            n_images += 1
        ds.close()
    if im:
        _write_json(d / "scene_camera.json", cams)
        _write_json(d / "scene_gt.json", gts)
        _write_json(d / "scene_gt_info.json", infos)
        n_scenes += 1
    return n_scenes, n_images, n_inst
