"""`enroll train`: fit `PoseNet` to a pose shard folder and report the paper's table.

Samples come through `enroll.shards.PoseShards` and a torch DataLoader; crops are resized to
`input_size` (and cached decoded after their first read, so later epochs skip HDF5). The errors
(`enroll.metrics`: translation in pixels of the original crop, orientation in degrees with the
symmetry removed) are reported for train and val, binned by occlusion, next to the best
constant prediction (the training labels' mean xy and mean rotation) measured the same way.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from enroll import metrics
from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import atomic_path
from enroll.shards import PoseShards
from enroll.train.config import TrainConfig
from enroll.train.model import PoseNet, pose_loss

log = logging.getLogger(__name__)


class TrainProgress(Protocol):
    def epoch_started(self, epoch: int, steps: int) -> None: ...

    def step_done(self, epoch: int, step: int, loss: float) -> None: ...


@dataclass(frozen=True)
class Errors:
    """Mean translation (px of the crop) and orientation (deg) errors, and per occlusion bin."""

    translation_px: float
    orientation_deg: float
    bins: tuple[tuple[str, int, float, float], ...]  # (label, count, translation, orientation)


@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path
    seconds: float
    epochs_done: int
    train: Errors
    val: Errors
    baseline_val: Errors
    per_object: dict = field(default_factory=dict)  # name -> (val Errors)


class _Crops(Dataset):
    """PoseShards samples as tensors: image (3, s, s) float in [0, 1], xy (2,), quat (4,),
    block (class index), and the sample's position in the split."""

    def __init__(self, folder: Path, split: str, size: int, classes: list[int]) -> None:
        self.ds = PoseShards(folder, split, fields=("rgb", "xy", "quat", "class_id"))
        self.size = size
        self.block = {c: i for i, c in enumerate(classes)}
        self.cache: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int):
        hit = self.cache.get(i)
        if hit is None:
            import cv2

            s = self.ds[i]
            img = cv2.resize(s["rgb"], (self.size, self.size), interpolation=cv2.INTER_AREA)
            hit = (
                torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))),
                torch.from_numpy(np.asarray(s["xy"], np.float32)),
                torch.from_numpy(np.asarray(s["quat"], np.float32)),
                self.block.get(int(s["class_id"]), 0),
            )
            self.cache[i] = hit
        img, xy, q, b = hit
        return img.float() / 255.0, xy, q, b, i


def _symmetries(manifest: dict) -> dict[int, object]:
    """class id -> enroll.synth.labels.Symmetry from the manifest's symmetry JSON."""
    from enroll.symmetry import SymmetrySpec
    from enroll.synth.source import symmetry_of

    out = {}
    for name, cid in manifest["objects"].items():
        spec = SymmetrySpec.from_json(manifest.get("symmetry", {}).get(name))
        out[int(cid)] = symmetry_of(spec)[0]
    return out


def _errors(xy_p, q_p, xy_t, R_t, cls, occ, syms, crop) -> Errors:
    tr = metrics.translation_error_px(xy_p, xy_t, crop)
    ori = np.zeros(len(tr))
    for c, sym in syms.items():
        sel = cls == c
        if sel.any():
            ori[sel] = metrics.quat_orientation_error_deg(R_t[sel], q_p[sel], sym)
    bt = metrics.by_occlusion(tr, occ)
    bo = metrics.by_occlusion(ori, occ)
    return Errors(
        float(tr.mean()) if len(tr) else float("nan"),
        float(ori.mean()) if len(ori) else float("nan"),
        tuple((a.label, a.count, a.mean, b.mean) for a, b in zip(bt, bo)),
    )


def mean_quat(q: np.ndarray) -> np.ndarray:
    """(4,) the chordal L2 mean of unit quaternions (N, 4): the eigenvector of Σ q qᵀ with the
    largest eigenvalue (sign-blind, so q and −q count alike)."""
    w, v = np.linalg.eigh(np.einsum("ni,nj->ij", q, q))
    m = v[:, -1]
    return -m if m[0] < 0 else m


def _labels(folder: Path, split: str) -> dict[str, np.ndarray]:
    from enroll.report import load_fields

    return load_fields(folder, split, ("xy", "quat", "R", "class_id", "occlusion"))


def _predict(net, loader) -> tuple[np.ndarray, np.ndarray]:
    net.eval()
    xs, qs, order = [], [], []
    with torch.no_grad():
        for img, _xy, _q, b, i in loader:
            xy, q = net(img, b)
            xs.append(xy.numpy())
            qs.append(q.numpy())
            order.append(i.numpy())
    idx = np.concatenate(order)
    xy, q = np.concatenate(xs), np.concatenate(qs)
    out_xy, out_q = np.empty_like(xy), np.empty_like(q)
    out_xy[idx], out_q[idx] = xy, q
    return out_xy, out_q


def save_checkpoint(path: Path, checkpoint: dict) -> None:
    """torch.save `checkpoint` to `path` whole or not at all (fileio), read back before the
    rename: PyTorch's zip writer reports a full disk as a RuntimeError, not an OSError."""

    def loads(tmp: Path) -> None:
        try:
            back = torch.load(tmp, map_location="cpu", weights_only=False)
        except (RuntimeError, EOFError, OSError) as e:
            raise StorageError(f"cannot write {path}: the checkpoint does not read back ({e})")
        if set(back) != set(checkpoint):
            raise StorageError(f"cannot write {path}: the checkpoint does not read back whole")

    with atomic_path(path, check=loads) as tmp:
        try:
            torch.save(checkpoint, tmp)
        except RuntimeError as e:
            raise StorageError(f"cannot write {path}: {str(e).splitlines()[0]}") from e


def train(config: TrainConfig, progress: TrainProgress | None = None) -> TrainResult:
    """Train, evaluate, save the checkpoint; see the module doc."""
    t_start = time.perf_counter()
    torch.manual_seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    folder = Path(config.shards)
    manifest = (
        json.loads((folder / "manifest.json").read_text())
        if (folder / "manifest.json").exists()
        else None
    )
    if manifest is None:
        PoseShards(folder)  # raises the StorageError that explains it
    crop = int(manifest["crop_size"])
    classes = sorted(int(c) for c in manifest["objects"].values())
    syms = _symmetries(manifest)
    train_ds = _Crops(folder, "train", config.input_size, classes)
    val_ds = _Crops(folder, "val", config.input_size, classes)
    if not len(train_ds) or not len(val_ds):
        raise InvalidInputError(f"{folder}: training needs both train and val samples")
    gen = torch.Generator().manual_seed(config.seed)
    loader = DataLoader(
        train_ds,
        batch_size=config.batch_size,
        shuffle=True,
        generator=gen,
        num_workers=config.workers,
        drop_last=len(train_ds) > config.batch_size,
    )
    blocks = len(classes) if config.head == "multi" else 1
    net = PoseNet(config.input_size, blocks)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    steps = len(loader) * config.epochs
    done_steps = 0

    def set_lr() -> None:
        # warm up, then a cosine to 0 over whichever ends first, the steps or the time allowed:
        # a run cut short by --max-minutes still ends on a small learning rate
        p = max(done_steps / steps, (time.perf_counter() - t_start) / (config.max_minutes * 60))
        warm = min(1.0, (done_steps + 1) / max(1, steps // 20))
        lr = config.lr * warm * 0.5 * (1 + np.cos(np.pi * min(p, 1.0)))
        for g in opt.param_groups:
            g["lr"] = lr

    epochs_done = 0
    out_of_time = False
    for epoch in range(config.epochs):
        net.train()
        if progress is not None:
            progress.epoch_started(epoch, len(loader))
        for step, (img, xy, q, b, _i) in enumerate(loader):
            set_lr()
            p_xy, p_q = net(img, b)
            loss = pose_loss(p_xy, p_q, xy, q)
            opt.zero_grad()
            loss.backward()
            opt.step()
            done_steps += 1
            if progress is not None:
                progress.step_done(epoch, step, float(loss.detach()))
            if time.perf_counter() - t_start > config.max_minutes * 60:
                out_of_time = True
                log.warning("stopped after %.0f s (--max-minutes)", config.max_minutes * 60)
                break
        epochs_done = epoch + 1
        if out_of_time:
            break

    ckpt = config.checkpoint if config.checkpoint is not None else folder / "pose_net.pt"
    save_checkpoint(
        ckpt,
        {
            "state_dict": net.state_dict(),
            "input_size": config.input_size,
            "blocks": blocks,
            "classes": classes,
            "crop_size": crop,
            "epochs": epochs_done,
        },
    )

    ev = dict(batch_size=128, shuffle=False, num_workers=config.workers)
    lab_tr, lab_va = _labels(folder, "train"), _labels(folder, "val")
    xy_tr, q_tr = _predict(net, DataLoader(train_ds, **ev))
    xy_va, q_va = _predict(net, DataLoader(val_ds, **ev))

    def errs(xy, q, lab):
        return _errors(xy, q, lab["xy"], lab["R"], lab["class_id"], lab["occlusion"], syms, crop)

    # the best constant prediction, measured on val in the same way
    n_va = len(lab_va["xy"])
    const_xy = np.repeat(lab_tr["xy"].mean(0, keepdims=True), n_va, 0)
    const_q = np.repeat(mean_quat(lab_tr["quat"].astype(np.float64))[None], n_va, 0)
    val = errs(xy_va, q_va, lab_va)
    per_object = {}
    for name, cid in manifest["objects"].items():
        sel = lab_va["class_id"] == int(cid)
        per_object[name] = _errors(
            xy_va[sel],
            q_va[sel],
            lab_va["xy"][sel],
            lab_va["R"][sel],
            lab_va["class_id"][sel],
            lab_va["occlusion"][sel],
            syms,
            crop,
        )
    return TrainResult(
        checkpoint=ckpt,
        seconds=time.perf_counter() - t_start,
        epochs_done=epochs_done,
        train=errs(xy_tr, q_tr, lab_tr),
        val=val,
        baseline_val=errs(const_xy, const_q, lab_va),
        per_object=per_object,
    )


def format_table(r: TrainResult) -> list[str]:
    """The paper's table as text lines: translation px / orientation deg, train and val, per
    object, by occlusion, the constant baseline beside them."""
    lines = [
        f"{'':<26}{'translation [px]':>18}{'orientation [deg]':>19}",
        f"{'train':<26}{r.train.translation_px:>18.2f}{r.train.orientation_deg:>19.2f}",
        f"{'val':<26}{r.val.translation_px:>18.2f}{r.val.orientation_deg:>19.2f}",
        f"{'val, constant prediction':<26}{r.baseline_val.translation_px:>18.2f}"
        f"{r.baseline_val.orientation_deg:>19.2f}",
    ]
    if len(r.per_object) > 1:
        for name, e in r.per_object.items():
            lines.append(f"{'val ' + name:<26}{e.translation_px:>18.2f}{e.orientation_deg:>19.2f}")
    lines.append("val by occlusion [%]      samples  translation  orientation")
    for label, n, t, o in r.val.bins:
        lines.append(f"  {label:<22}{n:>9}{t:>13.2f}{o:>13.2f}")
    lines.append(f"{r.epochs_done} epochs in {r.seconds:.0f} s")
    return lines
