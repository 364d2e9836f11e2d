"""`enroll export bop`: the written dataset checked against bop_toolkit's format document
(docs/bop_datasets_format.md) and its reading conventions (inout.load_json with keys_to_int,
load_ply, 'IMID_GTID.png' mask names, row-major matrices, millimetres), and against the truth
of the simulated capture."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from enroll.cli import main
from enroll.dataset import read_png
from enroll.errors import InvalidInputError
from enroll.export.bop import COMPOSITE_SPLIT, REAL_SPLIT, bbox_xywh, export_bop
from enroll.synth.compositor import PoseConfig
from enroll.synth.run import SynthConfig, synthesize
from tests.synth_helpers import synth_root, write_true_alignment

NAME = "epsom_salts"
ID6 = re.compile(r"^\d{6}$")


def _load_json(path: Path) -> dict:
    """As bop_toolkit's inout.load_json(path, keys_to_int=True) reads it."""
    d = json.loads(path.read_text())
    return {int(k) if k.lstrip("-").isdigit() else k: v for k, v in d.items()}


def _read_ply_mm(path: Path) -> np.ndarray:
    """Vertices of an ASCII PLY the way bop_toolkit's inout.load_ply parses the header."""
    lines = path.read_text().splitlines()
    assert lines[0] == "ply" and lines[1] == "format ascii 1.0"
    n = next(int(x.split()[2]) for x in lines if x.startswith("element vertex"))
    props = [x.split()[-1] for x in lines if x.startswith("property") and "list" not in x]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    start = lines.index("end_header") + 1
    return np.array([[float(v) for v in r.split()[:3]] for r in lines[start : start + n]])


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = synth_root(tmp_path_factory, "bop")
    # a symmetry to export: a 2-fold flip about x and a continuous axis z (as for the hand weight)
    write_true_alignment(
        root,
        NAME,
        {"continuous": [{"axis": [0, 0, 1]}], "discrete": [np.diag([1.0, -1, -1, 1]).tolist()]},
    )
    from enroll.align.state import ALIGNMENT_FILE, read_alignment_file
    from enroll.clouds import Alignment, write_model_cloud
    from enroll.dataset import ObjectDir

    obj = ObjectDir(root, NAME)
    write_model_cloud(obj, Alignment(read_alignment_file(obj.path / ALIGNMENT_FILE).T_obj_plate))
    synthesize(
        SynthConfig(
            objects=(NAME,), root=root, n=0, scenes=12, pose=PoseConfig(crop=160), workers=1
        )
    )
    return root


@pytest.fixture(scope="module")
def bop(root: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bop_out") / "ds"
    assert main(["export", "bop", "--object", NAME, "--root", str(root), "--out", str(out)]) == 0
    return out


def test_layout_and_names(bop: Path):
    assert (bop / "camera.json").exists()
    # how to point bop_toolkit's scripts at it: the dataset name, the split and split types
    readme = (bop / "README.md").read_text()
    for s in (f"--dataset {NAME}", "--dataset_split train", "real", "composite", "datasets_path"):
        assert s in readme
    assert sorted(p.name for p in (bop / "models").iterdir()) == [
        "models_info.json",
        "obj_000001.ply",  # class_id 1
    ]
    real = sorted(p.name for p in (bop / REAL_SPLIT).iterdir())
    assert real == ["000000", "000001"]  # one scene per sequence
    for scene in [bop / REAL_SPLIT / s for s in real] + [bop / COMPOSITE_SPLIT / "000000"]:
        gt = _load_json(scene / "scene_gt.json")
        for sub in ("rgb", "depth"):
            assert sorted(p.stem for p in (scene / sub).glob("*.png")) == [
                f"{i:06d}" for i in sorted(gt)
            ]
        masks = ["mask_visib"] + (["mask"] if scene.parent.name == REAL_SPLIT else [])
        for sub in masks:
            want = [f"{i:06d}_{j:06d}" for i in sorted(gt) for j in range(len(gt[i]))]
            assert sorted(p.stem for p in (scene / sub).glob("*.png")) == want
        assert set(_load_json(scene / "scene_camera.json")) == set(gt)
        assert set(_load_json(scene / "scene_gt_info.json")) == set(gt)
        assert (scene / "scene_gt_coco.json").exists()


def test_camera_and_models_info(root: Path, bop: Path):
    cam = json.loads((bop / "camera.json").read_text())
    assert set(cam) == {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"}
    seq = json.loads((root / NAME / "seq_000" / "sequence.json").read_text())
    K = np.array(seq["camera"]["K"])
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == pytest.approx(
        (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    )
    # BOP: depth image × depth_scale = millimetres
    assert cam["depth_scale"] == pytest.approx(seq["camera"]["depth_scale"] * 1000)

    info = _load_json(bop / "models" / "models_info.json")[1]
    pts = _read_ply_mm(bop / "models" / "obj_000001.ply")
    # millimetres: the epsom salts bag is ~ 10-25 cm, not 0.1-0.25 m
    assert 100 < info["diameter"] < 400
    for i, a in enumerate("xyz"):
        assert info[f"min_{a}"] == pytest.approx(pts[:, i].min(), abs=1e-3)
        assert info[f"size_{a}"] == pytest.approx(np.ptp(pts[:, i]), abs=1e-3)
    d = pts[:, None, :] - pts[None, :: max(1, len(pts) // 400), :]
    assert info["diameter"] >= np.sqrt((d**2).sum(-1)).max() - 1e-3
    (sym,) = info["symmetries_discrete"]
    assert len(sym) == 16  # a 4x4, row-major, flattened
    np.testing.assert_allclose(np.reshape(sym, (4, 4)), np.diag([1.0, -1, -1, 1]), atol=1e-9)
    assert info["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]


def test_real_scenes_hold_the_true_poses_in_mm_and_the_masks(root: Path, bop: Path):
    scene = bop / REAL_SPLIT / "000001"
    gt = _load_json(scene / "scene_gt.json")
    cams = _load_json(scene / "scene_camera.json")
    infos = _load_json(scene / "scene_gt_info.json")
    truth = json.loads((root / NAME / "seq_001" / "gt" / "poses.json").read_text())["views"]
    pts = _read_ply_mm(scene.parents[1] / "models" / "obj_000001.ply")
    for im, (g,) in gt.items():
        assert g["obj_id"] == 1
        R = np.reshape(g["cam_R_m2c"], (3, 3))  # row-major
        t = np.reshape(g["cam_t_m2c"], (3, 1))
        T_true = np.array(truth[im]["T_cam_obj"])
        # the capture's pose (measured plate angle) against the simulator's truth: < 1 deg, < 3 mm
        cosang = (np.trace(R.T @ T_true[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(min(1.0, cosang))) < 1.0
        assert np.linalg.norm(t[:, 0] - T_true[:3, 3] * 1000) < 3.0
        K = np.reshape(cams[im]["cam_K"], (3, 3))
        # the model (mm) projected with cam_K · (R p + t) lands on the exported mask
        uvw = (pts @ R.T + t.T) @ K.T
        uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
        mask = read_png(scene / "mask_visib" / f"{im:06d}_000000.png") > 0
        full = read_png(scene / "mask" / f"{im:06d}_000000.png") > 0
        inside = mask[uv[:, 1].clip(0, mask.shape[0] - 1), uv[:, 0].clip(0, mask.shape[1] - 1)]
        assert inside.mean() > 0.9
        depth = read_png(scene / "depth" / f"{im:06d}.png")
        assert depth.dtype == np.uint16
        # depth × depth_scale is millimetres: the object stands ~ |t| away
        z_mm = np.median(depth[mask & (depth > 0)]) * cams[im]["depth_scale"]
        assert abs(z_mm - t[2, 0]) < 150
        (inf,) = infos[im]
        # calc_gt_info's counts: all over the model's silhouette (mask/, the object is in the
        # image), visible over mask_visib, which lies within it
        assert not (mask & ~full).any()
        assert inf["px_count_all"] == int(full.sum()) and inf["px_count_visib"] == int(mask.sum())
        assert (
            inf["visib_fract"] == pytest.approx(mask.sum() / full.sum())
            and inf["visib_fract"] > 0.9
        )
        assert inf["px_count_valid"] == int((full & (depth > 0)).sum())
        assert inf["bbox_obj"] == bbox_xywh(full) and inf["bbox_visib"] == bbox_xywh(mask)


def test_composite_scenes_hold_every_pasted_instance(root: Path, bop: Path):
    from enroll.shards import SegScenes

    scene = bop / COMPOSITE_SPLIT / "000000"
    gt = _load_json(scene / "scene_gt.json")
    cams = _load_json(scene / "scene_camera.json")
    infos = _load_json(scene / "scene_gt_info.json")
    pts = _read_ply_mm(bop / "models" / "obj_000001.ply")
    shard = SegScenes(root / "shards" / f"{NAME}_scenes", "train")
    occluded = truncated = 0
    for im in range(min(len(shard), len(gt))):
        s = shard[im]
        n = int(s["obj_count"])
        assert len(gt[im]) == n >= 1
        K = np.reshape(cams[im]["cam_K"], (3, 3))
        for j in range(n):
            R = np.reshape(gt[im][j]["cam_R_m2c"], (3, 3))
            t = np.array(gt[im][j]["cam_t_m2c"])
            np.testing.assert_allclose(R, s["obj_R"][j], atol=1e-6)
            np.testing.assert_allclose(t, s["obj_t"][j] * 1000, rtol=1e-6)
            full = read_png(scene / "mask" / f"{im:06d}_{j:06d}.png") > 0
            visib = read_png(scene / "mask_visib" / f"{im:06d}_{j:06d}.png") > 0
            assert np.array_equal(visib, s["instance"] == s["obj_instance"][j])
            assert np.array_equal(full, s["obj_mask"][j] > 0)
            assert not (visib & ~full).any()  # what is seen lies inside the silhouette
            occluded += int(full.sum() > visib.sum())
            # the model under the exported pose lands inside the full silhouette, occluded or not
            uvw = (pts @ R.T + t) @ K.T
            uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
            h, w = full.shape
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            assert full[uv[ok, 1], uv[ok, 0]].mean() > 0.9
            inf = infos[im][j]
            # the whole silhouette, outside the image too (calc_gt_info's 3x canvas)
            assert inf["px_count_all"] == int(s["obj_px_all"][j]) >= int(full.sum())
            truncated += int(s["obj_px_all"][j] > full.sum())
            assert inf["px_count_visib"] == int(visib.sum())
            assert inf["visib_fract"] == pytest.approx(visib.sum() / s["obj_px_all"][j], abs=1e-9)
            box = [int(v) for v in s["obj_bbox"][j]] if visib.any() else [-1, -1, -1, -1]
            assert inf["bbox_obj"] == box
            assert inf["bbox_visib"] == bbox_xywh(visib)
            assert inf["px_count_valid"] == int((full & (s["depth"] > 0)).sum())
    assert occluded >= 1  # some instance is partly covered, so mask and mask_visib differ
    assert truncated >= 1  # and some is cut by the image's edge


def test_bbox_convention_and_refusals(root: Path, bop: Path):
    m = np.zeros((10, 12), bool)
    m[2:5, 3:9] = True
    assert bbox_xywh(m) == [3, 2, 5, 2]  # x, y, max - min (bop_toolkit's misc.calc_2d_bbox)
    assert bbox_xywh(np.zeros((4, 4), bool)) == [-1, -1, -1, -1]
    with pytest.raises(InvalidInputError, match="--overwrite"):
        export_bop(root, NAME, bop)
    for p in (bop / REAL_SPLIT).iterdir():
        assert ID6.match(p.name)


# ---------------------------------------------------------------- COCO


def test_coco_rle_and_box_are_the_toolkits():
    from enroll.export.bop import coco_bbox, coco_rle

    # column-major pixels 0 1 | 1 1 | 1 0: runs of 1 zero, 4 ones, 1 zero
    m = np.array([[0, 1, 1], [1, 1, 0]], bool)
    assert coco_rle(m) == {"counts": [1, 4, 1], "size": [2, 3]}
    # a mask starting with a set pixel starts with an empty run of zeros
    assert coco_rle(np.array([[1, 0], [1, 0]], bool)) == {"counts": [0, 2, 2], "size": [2, 2]}
    assert coco_rle(np.zeros((2, 2), bool)) == {"counts": [4], "size": [2, 2]}
    assert coco_bbox(m) == [0, 0, 3, 2]  # COCO boxes: max - min + 1


def test_scene_gt_coco_loads_in_pycocotools_and_decodes_to_mask_visib(bop: Path):
    coco_mod = pytest.importorskip("pycocotools.coco")
    from enroll.export.bop import coco_bbox

    scenes = [bop / REAL_SPLIT / "000000", bop / COMPOSITE_SPLIT / "000000"]
    ignored = 0
    for scene in scenes:
        gt = _load_json(scene / "scene_gt.json")
        infos = _load_json(scene / "scene_gt_info.json")
        coco = coco_mod.COCO(str(scene / "scene_gt_coco.json"))
        assert sorted(coco.getImgIds()) == sorted(gt)
        assert coco.loadCats(coco.getCatIds()) == [{"id": 1, "name": "1", "supercategory": NAME}]
        n = 0
        for im in sorted(gt):
            img = coco.loadImgs(im)[0]
            assert (scene / img["file_name"]).exists()
            anns = coco.loadAnns(coco.getAnnIds(imgIds=im))
            visibs = [
                read_png(scene / "mask_visib" / f"{im:06d}_{k:06d}.png") > 0
                for k in range(len(gt[im]))
            ]
            kept = [k for k, v in enumerate(visibs) if v.any()]
            assert len(anns) == len(kept)  # an instance with nothing visible has none
            for a, k in zip(anns, kept):
                assert np.array_equal(coco.annToMask(a).astype(bool), visibs[k])
                full = read_png(scene / "mask" / f"{im:06d}_{k:06d}.png") > 0
                assert a["bbox"] == coco_bbox(full)  # amodal: the full mask's box
                assert a["category_id"] == gt[im][k]["obj_id"] == 1
                assert a["area"] == int(visibs[k].sum())
                assert a["ignore"] == (infos[im][k]["visib_fract"] < 0.1)
                ignored += int(a["ignore"])
            n += len(anns)
        assert [a["id"] for a in coco.dataset["annotations"]] == list(range(1, n + 1))


# ---------------------------------------------------------------- the toolkit's method

DELTA_MM = 15.0


def _toolkit_gt_info(mesh_mm, R, t_mm, K, depth_mm):
    """calc_gt_info for one instance, written out from bop_toolkit's script: the model's depth on
    a canvas 3x the image (the image in its middle), distance images as
    misc.depth_im_to_dist_im_fast, visibility.estimate_visib_mask_gt(delta, "bop19")."""
    from enroll.metrics import render_depth

    h, w = depth_mm.shape
    K3 = np.array(K, np.float64, copy=True)
    K3[0, 2] += w
    K3[1, 2] += h
    big = render_depth(mesh_mm, R, t_mm, K3, 3 * w, 3 * h)
    d_gt = big[h : 2 * h, w : 2 * w]
    xs = (np.arange(w) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h) - K[1, 2]) / K[1, 1]
    ray = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1)
    dist_gt, dist_im = d_gt * ray, depth_mm * ray
    diff = dist_gt.astype(np.float32) - dist_im.astype(np.float32)
    visib = ((diff <= DELTA_MM) | (dist_im == 0)) & (dist_gt > 0)
    yy, xx = np.nonzero(big > 0)
    n_all, n_vis = int((big > 0).sum()), int(visib.sum())
    box = [-1] * 4
    if n_vis:
        x0, y0 = xx.min() - w, yy.min() - h
        box = [x0, y0, xx.max() - w - x0, yy.max() - h - y0]
    return {"px_count_all": n_all, "visib_fract": n_vis / n_all if n_all else 0.0,
            "bbox_obj": box}, visib  # fmt: skip


def toolkit_check(bop: Path, split: str, mesh_m) -> dict:
    """Every instance of a split's scenes against calc_gt_info on the true mesh: the worst
    visib_fract difference, box corner difference (px), px_count_all ratio, and the least
    IoU of mask_visib with the depth-based visible mask, with their instance counts."""
    mesh = mesh_m.copy()
    mesh.vertices = mesh.vertices * 1000.0  # BOP: millimetres
    out = {"n": 0, "visib": 0.0, "box": 0, "all": 0.0, "iou": 1.0}
    for scene in sorted((bop / split).iterdir()):
        gt = _load_json(scene / "scene_gt.json")
        cams = _load_json(scene / "scene_camera.json")
        infos = _load_json(scene / "scene_gt_info.json")
        for im in sorted(gt):
            K = np.reshape(cams[im]["cam_K"], (3, 3))
            depth = read_png(scene / "depth" / f"{im:06d}.png") * cams[im]["depth_scale"]
            for k, g in enumerate(gt[im]):
                R = np.reshape(g["cam_R_m2c"], (3, 3))
                ref, visib = _toolkit_gt_info(mesh, R, np.array(g["cam_t_m2c"]), K, depth)
                inf = infos[im][k]
                mine = read_png(scene / "mask_visib" / f"{im:06d}_{k:06d}.png") > 0
                out["n"] += 1
                out["visib"] = max(out["visib"], abs(inf["visib_fract"] - ref["visib_fract"]))
                a, b = np.array(inf["bbox_obj"]), np.array(ref["bbox_obj"])
                corners = np.abs(np.r_[a[:2] - b[:2], a[:2] + a[2:] - b[:2] - b[2:]])
                out["box"] = max(out["box"], int(corners.max()))  # x0, y0, x1, y1
                out["all"] = max(out["all"], abs(inf["px_count_all"] / ref["px_count_all"] - 1))
                union = (mine | visib).sum()
                out["iou"] = min(out["iou"], (mine & visib).sum() / union if union else 1.0)
    return out


def test_the_composite_scenes_agree_with_the_toolkits_calc_gt_info(bop: Path):
    from enroll.devices.mock.objects import demo_mesh

    got = toolkit_check(bop, COMPOSITE_SPLIT, demo_mesh(NAME))
    print(f"\n{NAME} {COMPOSITE_SPLIT}: {got}")
    assert got["n"] >= 10
    assert got["visib"] <= 0.05
    assert got["box"] <= 2
    assert got["all"] <= 0.05
    assert got["iou"] >= 0.85


def test_the_captured_scenes_agree_with_the_toolkits_calc_gt_info(bop: Path):
    """The real split's scene_gt_info against calc_gt_info run on the true mesh: the export's
    counts and boxes come from the reconstructed mesh, its visible part from the capture."""
    from enroll.devices.mock.objects import demo_mesh

    got = toolkit_check(bop, REAL_SPLIT, demo_mesh(NAME))
    print(f"\n{NAME} {REAL_SPLIT}: {got}")
    assert got["n"] >= 8  # every captured view
    assert got["visib"] <= 0.05
    assert got["all"] <= 0.05
    assert got["iou"] >= 0.85


@pytest.mark.xfail(
    strict=True,
    reason="issue 19: the box from the reconstructed mesh is up to 4 px from calc_gt_info's on the "
    "true mesh; not yet split between the reconstruction and the pixel-centre conventions (the "
    "export ray-casts at integer pixel coordinates, the toolkit's renderer at +0.5)",
)
def test_the_captured_scenes_boxes_are_within_2_px_of_the_toolkits(bop: Path):
    from enroll.devices.mock.objects import demo_mesh

    assert toolkit_check(bop, REAL_SPLIT, demo_mesh(NAME))["box"] <= 2


def test_composite_depth_scale_is_the_shards_own(root: Path, tmp_path: Path):
    """Scene shards in another depth unit (0.25 mm: the depth halved, the attribute doubled):
    the export's depth × depth_scale is still millimetres, the true mesh's depth at the pose."""
    import shutil

    import h5py

    from enroll.devices.mock.objects import demo_mesh
    from enroll.metrics import render_depth
    from enroll.shards import SegScenes

    src = root / "shards" / f"{NAME}_scenes"
    folder = tmp_path / "scenes"
    shutil.copytree(src, folder)
    SegScenes(folder, "train").close()  # registers the shards' compression filter
    for f in folder.glob("*.h5"):
        with h5py.File(f, "r+") as h:
            g = h["seg"]
            g["depth"][...] = (g["depth"][...].astype(np.float64) / 2 + 0.5).astype(np.uint16)
            g.attrs["depth_scale"] = g.attrs["depth_scale"] * 2
    out = tmp_path / "ds"
    export_bop(root, NAME, out, scenes=folder)
    scene = out / COMPOSITE_SPLIT / "000000"
    gt, cams = _load_json(scene / "scene_gt.json"), _load_json(scene / "scene_camera.json")
    mesh = demo_mesh(NAME)
    mesh.vertices = mesh.vertices * 1000.0
    errs = []
    for im in sorted(gt)[:6]:
        assert cams[im]["depth_scale"] == pytest.approx(0.25)
        K = np.reshape(cams[im]["cam_K"], (3, 3))
        depth = read_png(scene / "depth" / f"{im:06d}.png") * cams[im]["depth_scale"]
        for k, g in enumerate(gt[im]):
            R, t = np.reshape(g["cam_R_m2c"], (3, 3)), np.array(g["cam_t_m2c"])
            z = render_depth(
                mesh, R, t, K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]], *depth.shape[::-1]
            )
            visib = read_png(scene / "mask_visib" / f"{im:06d}_{k:06d}.png") > 0
            px = visib & (depth > 0) & (z > 0)
            errs.append(np.median(np.abs(depth[px] - z[px])))
    assert len(errs) >= 3 and max(errs) < 3.0  # mm (0.25 mm steps, sensor noise)


def test_scene_gt_coco_of_a_written_scene(tmp_path: Path):
    """calc_gt_coco's rules on a scene written here: an instance with an empty mask_visib has
    no annotation (and takes no id), `ignore` below 10 % visible, ids from 1."""
    from enroll.dataset import write_png
    from enroll.export.bop import write_scene_coco

    scene = tmp_path / COMPOSITE_SPLIT / "000000"
    full = np.zeros((6, 8), np.uint8)
    full[1:5, 2:7] = 255
    visib = [full.copy(), np.zeros_like(full), full.copy()]
    visib[2][1:5, 2:6] = 0  # 4 of 20 pixels seen: visib_fract 0.2
    visib[0][1:5, 3:7] = 0  # 4 of 20: but say 0.05 in the info, below the bar
    gt = {"3": [{"obj_id": 1}, {"obj_id": 1}, {"obj_id": 1}]}
    info = {"3": [{"visib_fract": 0.05}, {"visib_fract": 0.0}, {"visib_fract": 0.2}]}
    scene.mkdir(parents=True)
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(info))
    write_png(scene / "rgb" / "000003.png", np.zeros((6, 8, 3), np.uint8))
    for k, v in enumerate(visib):
        write_png(scene / "mask" / f"000003_{k:06d}.png", full)
        write_png(scene / "mask_visib" / f"000003_{k:06d}.png", v)
    write_scene_coco(scene, [1], "obj")
    coco = json.loads((scene / "scene_gt_coco.json").read_text())
    assert [im["id"] for im in coco["images"]] == [3]
    assert coco["images"][0]["file_name"] == "rgb/000003.png"
    assert (coco["images"][0]["width"], coco["images"][0]["height"]) == (8, 6)
    anns = coco["annotations"]
    assert [a["id"] for a in anns] == [1, 2]  # the empty instance is skipped
    assert [a["ignore"] for a in anns] == [True, False]
    assert [a["area"] for a in anns] == [4, 4]
    assert [a["bbox"] for a in anns] == [[2, 1, 5, 4]] * 2  # the full mask's, +1 (COCO)
    assert coco["info"]["description"] == f"obj_{COMPOSITE_SPLIT}"
