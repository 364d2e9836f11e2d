"""`enroll report`: a static HTML page showing whether an object's training data is right.

    write_report(root, "hand_weight")  ->  <root>/report/hand_weight/index.html (+ PNGs)

The page (template and style in web/report/) shows a grid of pose samples with the object frame
projected on them, the viewing directions on the sphere, histograms of the in-plane angle and
of occlusion, the train/val split per source view, the capture masks over their images and the
alignment's per-sequence registration figures. Plots are matplotlib (Agg, no display needed).
"""

from __future__ import annotations

import html
import logging
import string
from pathlib import Path

import h5py
import numpy as np

from enroll.errors import StorageError
from enroll.fileio import atomic_path, write_text_atomic, writer_lock

log = logging.getLogger(__name__)

TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "web" / "report"
SMALL_FIELDS = ("xy", "quat", "R", "t", "K", "occlusion", "source", "index")


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path) -> None:
    """Write a figure as PNG whole or not at all (fileio), and free it either way."""
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=80, format="png")
    finally:
        _plt().close(fig)


def load_fields(folder: Path, split: str, fields=SMALL_FIELDS) -> dict[str, np.ndarray]:
    """The small per-sample arrays of one split, whole (not the images): name -> (N, ...)."""
    from enroll.shards import PoseShards

    ds = PoseShards(folder, split)
    parts: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    for name in ds.files:
        with h5py.File(ds.folder / name, "r") as f:
            for k in fields:
                parts[k].append(f["pose"][k][()])
    return {k: (np.concatenate(v) if v else np.zeros((0,), np.float32)) for k, v in parts.items()}


def draw_axes(rgb: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, length_m: float):
    """Copy of the crop (S, S, 3) with the object frame (R, t in the camera, K the crop's)
    drawn: x red, y green, z blue, a white ring at the origin."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64) * length_m
    cam = pts @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    if np.any(cam[:, 2] <= 1e-6):
        return img
    uv = cam @ np.asarray(K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:3]
    o = tuple(int(round(c)) for c in uv[0])
    for k, colour in zip((1, 2, 3), ((255, 0, 0), (0, 220, 0), (40, 80, 255))):
        cv2.line(img, o, tuple(int(round(c)) for c in uv[k]), colour, 2, cv2.LINE_AA)
    cv2.circle(img, o, 5, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def _samples_grid(folder: Path, out: Path, length_m: float, n: int = 12) -> None:
    from enroll.shards import PoseShards
    from enroll.synth.crop import xy_to_pixel

    plt = _plt()
    picks = []
    for split in ("train", "val"):
        ds = PoseShards(folder, split)
        k = n * 2 // 3 if split == "train" else n - n * 2 // 3
        for i in np.linspace(0, len(ds) - 1, k).astype(int) if len(ds) else []:
            picks.append((split, ds[int(i)]))
    cols = 6
    rows = max(1, int(np.ceil(len(picks) / cols)))
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.4 * rows))
    for ax in np.ravel(axes):
        ax.axis("off")
    for ax, (split, s) in zip(np.ravel(axes), picks):
        S = s["rgb"].shape[0]
        img = draw_axes(s["rgb"], s["R"], s["t"], s["K"], length_m)
        ax.imshow(img)
        u, v = xy_to_pixel(s["xy"], S)
        ax.plot([u], [v], "+", color="yellow", ms=10, mew=1.5)
        ax.set_title(
            f"{split} #{int(s['index'])}  occ {float(s['occlusion']) * 100:.0f}%", fontsize=8
        )
    fig.tight_layout()
    _save(fig, out)


def _view_dirs(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions from the object origin to the camera, object frame."""
    d = -np.einsum("nji,nj->ni", R, t)  # -Rᵀ t
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sphere(train: dict, val: dict, out: Path) -> None:
    plt = _plt()
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    ax.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="#ccc", lw=0.4)
    for d, colour, label in ((train, "tab:blue", "train"), (val, "tab:orange", "val")):
        if len(d["R"]):
            p = _view_dirs(d["R"], d["t"])
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=4, c=colour, label=label, depthshade=False)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(loc="upper left")
    fig.tight_layout()
    _save(fig, out)


def inplane_deg(source: np.ndarray, rotations_per_view: int) -> np.ndarray:
    """(N,) the in-plane angle's bin start, degrees: rotation index r of n/V, 360 · r / (n/V)
    (the exact angle adds a uniform fraction of one bin)."""
    return 360.0 * source[:, 2].astype(np.float64) / max(rotations_per_view, 1)


def _histograms(train: dict, val: dict, rotations_per_view: int, out: Path) -> None:
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    both = [d for d in (train, val) if len(d["source"])]
    src = np.concatenate([d["source"] for d in both])
    occ = np.concatenate([d["occlusion"] for d in both])
    a.hist(inplane_deg(src, rotations_per_view), bins=np.linspace(0, 360, 37), color="tab:blue")
    a.set_xlabel("in-plane angle [deg]")
    a.set_ylabel("samples")
    b.hist(occ * 100, bins=np.linspace(0, 50, 11), color="tab:red")
    b.set_xlabel("occlusion [%]")
    fig.tight_layout()
    _save(fig, out)


def _split(train: dict, val: dict, views: int, out: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 2.6))
    per = {}
    for d, name in ((train, "train"), (val, "val")):
        seq_view = d["source"][:, :2] if len(d["source"]) else np.zeros((0, 2), int)
        keys = [f"{s}:{v}" for s, v in seq_view]
        per[name] = keys
    order = sorted(set(per["train"]) | set(per["val"]), key=lambda k: tuple(map(int, k.split(":"))))
    x = np.arange(len(order))
    for name, colour in (("train", "tab:blue"), ("val", "tab:orange")):
        counts = [per[name].count(k) for k in order]
        ax.bar(x, counts, color=colour, label=name, width=0.9)
    ax.set_xlabel("source view (sequence:view)")
    ax.set_ylabel("samples")
    ax.set_xticks(x[:: max(1, len(x) // 20)])
    ax.set_xticklabels(order[:: max(1, len(x) // 20)], fontsize=7)
    ax.legend()
    fig.tight_layout()
    _save(fig, out)
    nv = len(set(per["val"]))
    return (
        f"{len(per['train'])} train and {len(per['val'])} val samples; "
        f"{nv} of {len(order)} source views are in val."
    )


def _masks(root: Path, name: str, out: Path) -> None:
    import cv2

    from enroll.dataset import ObjectDir

    plt = _plt()
    seqs = ObjectDir(root, name).sequences()
    fig, axes = plt.subplots(1, max(1, len(seqs)), figsize=(4 * max(1, len(seqs)), 3.2))
    for ax, seq in zip(np.ravel(axes), seqs):
        v = seq.record().views[0]
        rgb, mask = seq.load_color(v), seq.load_mask(v) > 0
        over = rgb.copy()
        over[mask] = (0.5 * over[mask] + 0.5 * np.array([0, 255, 0])).astype(np.uint8)
        contours, _ = cv2.findContours(
            mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        cv2.drawContours(over, contours, -1, (255, 255, 0), 1)
        ax.imshow(over)
        ax.set_title(f"{seq.path.name} view 0", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    _save(fig, out)


def _alignment(root: Path, name: str, out: Path) -> tuple[str, str, str]:
    """(symmetry text, reference, HTML table); the figure of fitness and RMSE per sequence."""
    from enroll.align.state import ALIGNMENT_FILE, read_alignment_file
    from enroll.dataset import ObjectDir

    plt = _plt()
    rec = read_alignment_file(ObjectDir(root, name).path / ALIGNMENT_FILE)
    rows = ["<table><tr><th>sequence</th><th>fitness</th><th>RMSE [mm]</th><th>margin</th></tr>"]
    names, fit, rmse = [], [], []
    for seq in rec.T_obj_plate:
        f = rec.fits.get(seq)
        ref = seq == rec.reference
        cells = (
            ("reference", "–", "–")
            if ref or f is None or f.fitness is None
            else (
                f"{f.fitness:.3f}",
                f"{(f.rmse_m or 0) * 1e3:.2f}",
                "–" if f.margin is None else f"{f.margin:.3f}",
            )
        )
        rows.append(
            f"<tr><td>{html.escape(seq)}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"
        )
        if not ref and f is not None and f.fitness is not None:
            names.append(seq)
            fit.append(f.fitness)
            rmse.append((f.rmse_m or 0) * 1e3)
    rows.append("</table>")
    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 2.6))
    a.bar(names, fit, color="tab:green")
    a.set_ylim(0, 1)
    a.set_ylabel("fitness")
    b.bar(names, rmse, color="tab:purple")
    b.set_ylabel("inlier RMSE [mm]")
    fig.tight_layout()
    _save(fig, out)
    return rec.symmetry.describe(), str(rec.reference), "\n".join(rows)


def write_report(
    root: Path, name: str, shards: Path | None = None, out: Path | None = None
) -> Path:
    """Write <out or root/report/name>/index.html and its pictures; returns the page's path.
    shards: the object's shard folder (default <root>/shards/<name>)."""
    import enroll
    from enroll.dataset import now_iso, read_json

    folder = shards if shards is not None else root / "shards" / name
    if not (folder / "manifest.json").exists():
        raise StorageError(
            f"{folder} holds no finished shards: run enroll synthesize --object {name} first"
        )
    manifest = read_json(folder / "manifest.json")
    d = out if out is not None else root / "report" / name
    if d.exists() and not d.is_dir():
        raise StorageError(f"{d} is not a folder")
    with writer_lock(d, "enroll report"):
        train, val = load_fields(folder, "train"), load_fields(folder, "val")
        # axes a third of the object's distance-scaled crop: from its model cloud if there is one
        length = 0.05
        model = root / name / "model.ply"
        if model.exists():
            import open3d as o3d

            pts = np.asarray(o3d.io.read_point_cloud(str(model)).points)
            if len(pts):
                length = float(np.ptp(pts, axis=0).max()) * 0.5
        _samples_grid(folder, d / "samples.png", length)
        _sphere(train, val, d / "sphere.png")
        _histograms(train, val, int(manifest.get("rotations_per_view", 1)), d / "histograms.png")
        split_text = _split(train, val, int(manifest.get("views", 0)), d / "split.png")
        _masks(root, name, d / "masks.png")
        symmetry, reference, table = _alignment(root, name, d / "alignment.png")
        n = manifest.get("samples", {})
        values = {
            "object": html.escape(name),
            "summary": html.escape(
                f"{n.get('train', 0)} train + {n.get('val', 0)} val pose samples, crop "
                f"{manifest.get('crop_size')} px, {manifest.get('views')} source views × "
                f"{manifest.get('rotations_per_view')} in-plane rotations, split by "
                f"{manifest.get('split_by')}"
            ),
            "split_text": html.escape(split_text),
            "symmetry": html.escape(symmetry),
            "reference": html.escape(reference),
            "alignment_table": table,
            "version": html.escape(getattr(enroll, "__version__", "")),
            "created": html.escape(now_iso()),
            "shards": html.escape(str(folder)),
        }
        page = string.Template((TEMPLATE_DIR / "index.html").read_text()).substitute(values)
        # the stylesheet first: a page is never left pointing at a missing or older one
        write_text_atomic(d / "report.css", (TEMPLATE_DIR / "report.css").read_text())
        write_text_atomic(d / "index.html", page)
    log.info("wrote %s", d / "index.html")
    return d / "index.html"
