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
        scene_gt_coco.json           COCO annotations of the scene, as calc_gt_coco writes them
        rgb/IMID.png  depth/IMID.png  mask/IMID_GTID.png  mask_visib/IMID_GTID.png
      README.md                      this layout, and how to run bop_toolkit's scripts on it

The mesh must be current (built from the present alignment and captures): a missing or stale
one is built first (`enroll.mesh.build_mesh`, into the object's folder). In the captured scenes
`mask/` is the mesh's full silhouette ray-cast at the view's pose (amodal, as bop_toolkit renders
it) and `mask_visib/` the capture's own mask (the part the camera saw).
Image and ground-truth ids are 6-digit; GTID is the instance's index in scene_gt.json's list.
The model frame is the alignment's object frame (the poses are in it), not BOP's bounding-box
centre. In the composite scenes `mask/` is each pasted object's full silhouette in the image as
the shard keeps it (`obj_mask`: the cut-out as pasted, before nearer objects cover it), and
scene_gt_info follows bop_toolkit's calc_gt_info: px_count_all and bbox_obj from the whole
silhouette, the part a truncated object has outside the image included and its box not clipped
(the compositor's `obj_px_all`, `obj_bbox`: the toolkit renders the model on a canvas three
times the image), boxes as its `misc.calc_2d_bbox` (w = max - min), visib_fract = visible / all.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import describe_os_error, write_text_atomic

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
    """Whole or not at all (fileio; creates the folder); OSError -> StorageError naming it."""
    # bop_toolkit's inout.save_json writes keys sorted; numbers as plain JSON numbers
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True))


def _make_folder(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise StorageError(f"cannot write to {path}: {describe_os_error(e)}") from e


def _png(path: Path, img: np.ndarray) -> None:
    from enroll.dataset import write_png

    write_png(path, img)  # whole or not at all, the folder created


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the mask's set pixels as scene_gt_info has them (bop_toolkit's
    `misc.calc_2d_bbox`: w = max x - min x, h = max y - min y, so a one-pixel mask is 0 wide);
    [-1, -1, -1, -1] for an empty mask (as calc_gt_info writes it)."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


def write_ply_mm(
    path: Path,
    points_m: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    faces: np.ndarray | None = None,
) -> None:
    """ASCII PLY in millimetres with normals, uchar colours and (F, 3) triangles (what
    bop_toolkit's inout.load_ply reads). points_m, normals: (N, 3); colors: (N, 3) in [0, 1].
    Whole or not at all (fileio)."""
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
    write_text_atomic(path, head + "\n".join(rows) + ("\n" if rows else ""))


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
    _make_folder(out)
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
            full, info = _captured_info(mesh, v, mask.astype(bool), depth)
            _png(d / "mask" / f"{im:06d}_{0:06d}.png", full.astype(np.uint8) * 255)
            visib = mask.astype(bool) & full
            _png(d / "mask_visib" / f"{im:06d}_{0:06d}.png", visib.astype(np.uint8) * 255)
            cams[str(im)] = _camera_entry(v.K, v.depth_scale)
            gts[str(im)] = [_gt(v.T_cam_obj, obj_id)]
            infos[str(im)] = [info]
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
    for split in (REAL_SPLIT, COMPOSITE_SPLIT):
        for scene_dir in sorted(p for p in (out / split).glob("[0-9]" * 6) if p.is_dir()):
            write_scene_coco(scene_dir, [obj_id], name)
    _write_readme(out, name, obj_id)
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


def _captured_info(mesh, view, seen: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, dict]:
    """mask/ ((H, W) bool, the mesh's silhouette in the image) and scene_gt_info of a captured
    view, as calc_gt_info computes them from the model: px_count_all and bbox_obj over the whole
    silhouette (on a canvas three times the image, the image in its middle, when it reaches the
    image's edge: a truncated object counts its pixels outside and its box is not clipped); the
    visible part is the capture's mask `seen` within the silhouette, so visib_fract <= 1."""
    from enroll.mesh.render import render_view

    full = _amodal_mask(mesh, view)
    info = _info(full, seen & full, depth)
    if full[0].any() or full[-1].any() or full[:, 0].any() or full[:, -1].any():
        h, w = full.shape
        K3 = np.array(view.K, np.float64, copy=True)
        K3[0, 2] += w
        K3[1, 2] += h
        big = render_view(mesh, K3, 3 * w, 3 * h, view.T_cam_obj).hit
        x0, y0, bw, bh = bbox_xywh(big)
        info["px_count_all"] = int(big.sum())
        info["bbox_obj"] = [x0 - w, y0 - h, bw, bh]
        n_all = info["px_count_all"]
        info["visib_fract"] = float(info["px_count_visib"] / n_all) if n_all else 0.0
    return full, info


def _export_scenes(folder: Path, split_dir: Path, obj_id: int, counts):
    """All scenes of the shard folder (train and val) as one BOP scene, 000000."""
    from enroll.shards import SegScenes

    n_scenes, n_images, n_inst = counts
    d = split_dir / f"{0:06d}"
    cams, gts, infos = {}, {}, {}
    im = 0
    for split in ("train", "val"):
        ds = SegScenes(folder, split)
        scale_m = _seg_depth_scale(ds, folder) if len(ds) else None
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
                i_list.append(_composite_info(s, j, full, visib))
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


def _seg_depth_scale(ds, folder: Path) -> float:
    """Metres per depth unit of a segmentation shard folder's scenes (their `depth_scale`
    attribute: the capture's unit, which the compositor keeps)."""
    v = ds.attrs(0).get("depth_scale")
    if v is None or not float(v) > 0:
        raise StorageError(
            f"{folder}: the scene shards carry no depth_scale; synthesize them again"
        )
    return float(v)


def _composite_info(s, j: int, full: np.ndarray, visib: np.ndarray) -> dict:
    """scene_gt_info of pasted object j of the scene row s, as calc_gt_info computes it: the
    whole silhouette's pixel count and unclipped box from the compositor (`obj_px_all`,
    `obj_bbox`), px_count_valid on the silhouette in the image, visib_fract = visible / all,
    both boxes [-1] * 4 when nothing is visible (the toolkit's rule)."""
    info = _info(full, visib, s["depth"])
    info["px_count_all"] = int(s["obj_px_all"][j])
    info["bbox_obj"] = [int(v) for v in s["obj_bbox"][j]]
    n_all, n_vis = info["px_count_all"], info["px_count_visib"]
    info["visib_fract"] = float(n_vis / n_all) if n_all else 0.0
    if n_vis == 0:
        info["bbox_obj"] = [-1, -1, -1, -1]
    return info


# ---------------------------------------------------------------- COCO


def coco_rle(mask: np.ndarray) -> dict:
    """Uncompressed COCO run-length encoding of the (H, W) bool mask, as bop_toolkit's
    `pycoco_utils.binary_mask_to_rle` makes it: {"counts": run lengths of the column-major
    pixels, starting with a (possibly empty) run of zeros, "size": [H, W]}."""
    m = np.asarray(mask, bool).ravel(order="F")
    if not m.size:
        return {"counts": [], "size": list(mask.shape)}
    edges = np.flatnonzero(m[1:] != m[:-1]) + 1
    runs = np.diff(np.concatenate(([0], edges, [m.size])))
    counts = ([0] if m[0] else []) + [int(v) for v in runs]
    return {"counts": counts, "size": [int(mask.shape[0]), int(mask.shape[1])]}


def coco_bbox(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of a non-empty mask as COCO has it (`pycoco_utils.bbox_from_binary_mask`:
    w = max - min + 1, unlike scene_gt_info's boxes)."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def write_scene_coco(scene_dir: Path, obj_ids: list[int], dataset: str) -> None:
    """scene_gt_coco.json of one written BOP scene, from its own files as bop_toolkit's
    scripts/calc_gt_coco.py makes it with --use_all_gt and the default amodal boxes: an image
    entry per image (id = image id, file_name relative to the scene folder), an annotation per
    instance whose mask_visib is not empty (ids from 1 in order; category_id = obj_id; RLE of
    mask_visib, its area; bbox of the full mask/; ignore when visib_fract < 0.1)."""
    import datetime

    from enroll.dataset import read_png
    from enroll.fileio import write_text_atomic

    split = scene_dir.parent.name
    gts = json.loads((scene_dir / "scene_gt.json").read_text())
    infos = json.loads((scene_dir / "scene_gt_info.json").read_text())
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(" ")
    images, anns = [], []
    ann_id = 1
    for key in sorted(gts, key=int):
        im = int(key)
        rgb = scene_dir / "rgb" / f"{im:06d}.png"
        size = None
        for k, inst in enumerate(gts[key]):
            visib = read_png(scene_dir / "mask_visib" / f"{im:06d}_{k:06d}.png") > 0
            size = visib.shape
            if not visib.any():
                continue
            full = read_png(scene_dir / "mask" / f"{im:06d}_{k:06d}.png") > 0
            if not full.any():
                continue
            anns.append(
                {
                    "id": ann_id,
                    "image_id": im,
                    "category_id": int(inst["obj_id"]),
                    "iscrowd": 0,
                    "area": int(visib.sum()),
                    "bbox": coco_bbox(full),
                    "segmentation": coco_rle(visib),
                    "width": int(visib.shape[1]),
                    "height": int(visib.shape[0]),
                    "ignore": bool(infos[key][k]["visib_fract"] < 0.1),
                }
            )
            ann_id += 1
        if size is None:
            size = read_png(rgb).shape[:2]
        images.append(
            {
                "id": im,
                "file_name": f"rgb/{im:06d}.png",
                "width": int(size[1]),
                "height": int(size[0]),
                "date_captured": now,
                "license": 1,
                "coco_url": "",
                "flickr_url": "",
            }
        )
    coco = {
        "info": {
            "description": f"{dataset}_{split}",
            "url": "https://github.com/thodan/bop_toolkit",
            "version": "0.1.0",
            "year": datetime.date.today().year,
            "contributor": "",
            "date_created": now,
        },
        "licenses": [],
        "categories": [{"id": i, "name": str(i), "supercategory": dataset} for i in obj_ids],
        "images": images,
        "annotations": anns,
    }
    write_text_atomic(scene_dir / "scene_gt_coco.json", json.dumps(coco))


# ---------------------------------------------------------------- the export's README


def _write_readme(out: Path, name: str, obj_id: int) -> None:
    """README.md of the export: what is in it and how bop_toolkit's scripts read it."""
    from enroll.fileio import write_text_atomic

    splits = [s for s in (REAL_SPLIT, COMPOSITE_SPLIT) if (out / s).is_dir()]
    write_text_atomic(out / "README.md", README.format(name=name, obj_id=obj_id,
                                                       splits=", ".join(f"`{s}`" for s in splits)))  # fmt: skip


README = """# {name}: a BOP-format dataset written by `enroll export bop`

One object, obj_id {obj_id}, in the BOP format (bop_toolkit's docs/bop_datasets_format.md):
`camera.json`, `models/` (obj_{obj_id:06d}.ply in millimetres, models_info.json with its
symmetries), and the splits {splits}, one folder per scene with scene_camera.json,
scene_gt.json, scene_gt_info.json, scene_gt_coco.json, rgb/, depth/, mask/, mask_visib/.

- `train_real`: one scene per captured sequence, the object alone on the turntable.
- `train_composite`: the composite scenes (the object's views pasted onto cluttered scenes,
  with exact poses), all in scene 000000. Other enrolled objects in them are not annotated.

Depth images times `depth_scale` (scene_camera.json) are millimetres. scene_gt_info follows
calc_gt_info (px_count_all and bbox_obj over the whole silhouette, outside the image too;
boxes w = max - min); scene_gt_coco.json follows calc_gt_coco with `--use_all_gt` (every
image: there is no test_targets file) and amodal boxes (`ignore` when visib_fract < 0.1).

## Running bop_toolkit's scripts on it

`bop_toolkit_lib/dataset_params.py` knows only the named BOP datasets, so teach it this one:

1. Put this folder at `<datasets_path>/{name}` (the folder's name is the dataset's name) and set
   `datasets_path` in `bop_toolkit_lib/config.py` (or the scripts' `--datasets_path`) to
   `<datasets_path>`.
2. In `get_model_params`, add `"{name}": [{obj_id}]` to `obj_ids`, and to
   `symmetric_obj_ids` `"{name}": [{obj_id}]` if models_info.json lists symmetries, else
   `"{name}": []`.
3. In `get_split_params`, add a branch `elif dataset_name == "{name}":` that sets
   `p["scene_ids"]` to the scene folders' numbers and `p["im_size"]` to (width, height) of
   camera.json (newer versions: also the modality and sensor entries their other branches
   set, e.g. `p["eval_modality"] = None`, `p["eval_sensor"] = None` where they exist).
4. Call the scripts with `--dataset {name} --dataset_split train` and
   `--dataset_split_type real` (the `train_real` split) or `composite` (`train_composite`):
   the toolkit's split folder is `<split>_<split_type>`. calc_gt_coco also wants
   `--use_all_gt`.

calc_gt_info and the VSD error render the model's triangles: `models/obj_{obj_id:06d}.ply` must
be the object's mesh (`enroll mesh`), not a bare point cloud.
"""
