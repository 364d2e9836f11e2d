"""Background scenes for the compositor: rendered cluttered totes, or the user's own photos.

    <root>/backgrounds/scene_NNNNN/
        color.png       8-bit RGB
        depth.png       16-bit, units of scene.json's depth_scale (0 = none); optional
        label.png       16-bit class per pixel (0 = background), names in scene.json; optional
        instance.png    16-bit instance per pixel (0 = none); optional
        scene.json      {"width", "height", "K" (3x3 or null), "depth_scale", "classes":
                         {"1": "tote", ...}, "source", "created", "format_version"}

A folder appears under its final name only once complete (written as `.partial`, renamed).

Rendered scenes come from the simulated rig's ray caster (`enroll.devices.mock.render`, used
read-only): a tote seen from above with random boxes and cylinders in it, an SR300-like sensor
model on top. The label map is cast separately from the same triangles, so it is exact.
"""

from __future__ import annotations

import glob
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from enroll.dataset import now_iso, read_json, read_png, write_json, write_png
from enroll.devices.base import Intrinsics
from enroll.errors import InvalidInputError, StorageError
from enroll.fileio import describe_os_error, writer_lock

log = logging.getLogger(__name__)

FOLDER = "backgrounds"
FORMAT_VERSION = 1
RENDER_CLASSES = {1: "tote", 2: "clutter"}
Progress = Callable[[int, int], None]


class NoBackgroundsError(StorageError):
    """There are no background scenes under the root: `enroll backgrounds render`."""


@dataclass(frozen=True)
class Scene:
    """One background scene as the compositor uses it.

    color (H, W, 3) uint8; depth (H, W) uint16 in `depth_scale` m or None; label, instance
    (H, W) uint16 or None; classes: class id in `label` -> name.
    """

    name: str
    color: np.ndarray
    depth: np.ndarray | None
    depth_scale: float
    label: np.ndarray | None
    instance: np.ndarray | None
    classes: dict[int, str]
    K: np.ndarray | None


def scene_dirs(root: Path) -> list[Path]:
    d = root / FOLDER
    return sorted(p for p in d.glob("scene_[0-9]*") if p.suffix != ".partial" and p.is_dir())


def require_scenes(root: Path) -> list[Path]:
    dirs = scene_dirs(root)
    if not dirs:
        raise NoBackgroundsError(
            f"no background scenes under {root / FOLDER}: run enroll backgrounds render "
            "(or enroll backgrounds add YOUR_SCENES)"
        )
    return dirs


def load_scene(path: Path, labels: bool = True) -> Scene:
    """A background scene; labels=False leaves its class map unread (None): pose samples only
    use its colour, depth and instances."""
    meta = read_json(path / "scene.json")

    def opt(name: str) -> np.ndarray | None:
        f = path / name
        return read_png(f) if f.exists() else None

    color = read_png(path / "color.png")
    K = meta.get("K")
    return Scene(
        path.name,
        color,
        opt("depth.png"),
        float(meta.get("depth_scale", 0.001)),
        opt("label.png") if labels else None,
        opt("instance.png"),
        {int(k): str(v) for k, v in meta.get("classes", {}).items()},
        None if K is None else np.asarray(K, np.float64),
    )


def _next_index(root: Path) -> int:
    dirs = sorted((root / FOLDER).glob("scene_[0-9]*"))
    return 1 + max((int(p.name.split(".")[0][6:]) for p in dirs), default=-1)


def _write_scene(root: Path, index: int, files: dict[str, np.ndarray], meta: dict) -> Path:
    """Write one scene as `.partial` and rename it into place; call it holding the lock."""
    final = root / FOLDER / f"scene_{index:05d}"
    tmp = final.with_name(final.name + ".partial")
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    except OSError as e:
        raise StorageError(f"cannot write to {final.parent}: {describe_os_error(e)}") from e
    for name, img in files.items():
        write_png(tmp / name, img)
    write_json(tmp / "scene.json", {**meta, "created": now_iso(), "format_version": FORMAT_VERSION})
    try:
        os.replace(tmp, final)
    except OSError as e:
        raise StorageError(f"cannot move {tmp} into place: {describe_os_error(e)}") from e
    return final


@contextmanager
def _writing(root: Path, what: str) -> Iterator[None]:
    """Hold <root>/backgrounds/'s writer lock: two runs would pick the same scene numbers."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise InvalidInputError(f"--root {root} is not a folder")
    with writer_lock(root / FOLDER, what):
        yield


# ---------------------------------------------------------------- rendering


@dataclass(frozen=True)
class RenderConfig:
    """Simulated tote scenes. Sizes in metres; the camera looks down from `height_m`."""

    width: int = 640
    height: int = 480
    fx: float = 615.0
    depth_scale: float = 0.000125
    height_m: float = 0.75
    tilt_deg: tuple[float, float] = (0.0, 20.0)
    tote_m: tuple[float, float, float] = (0.60, 0.40, 0.20)
    items: tuple[int, int] = (4, 12)
    noise: bool = True

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise InvalidInputError(
                f"--width and --height must be positive (got {self.width}x{self.height})"
            )
        if not (self.fx > 0 and self.depth_scale > 0 and self.height_m > 0):
            raise InvalidInputError("fx, depth_scale and height_m must be positive")


def _albedo(rgb: np.ndarray, period: float, phase: np.ndarray):
    def albedo(h) -> np.ndarray:
        p = h.points
        s = (
            0.82
            + 0.09 * np.sin(p[:, 0] / period + phase[0])
            + 0.09 * np.sin(p[:, 1] / period * 1.7 + phase[1])
        )
        s += 0.05 * np.sin((p[:, 0] + p[:, 2]) / (period * 0.21) + phase[2])
        return np.clip(rgb[None, :] * s[:, None], 0.0, 1.0).astype(np.float32)

    return albedo


def _surface(name: str, mesh, rgb: np.ndarray, rng: np.random.Generator):
    from enroll.devices.mock.surfaces import Surface

    return Surface(
        name,
        np.asarray(mesh.vertices, np.float32),
        np.asarray(mesh.faces, np.uint32),
        _albedo(rgb, rng.uniform(0.005, 0.05), rng.uniform(0, 6.3, 3)),
        np.zeros(len(mesh.faces), bool),
    )


def render_scene(config: RenderConfig, seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """One cluttered tote: ({"color", "depth", "label", "instance"} images, scene.json fields)."""
    import open3d as o3d
    import trimesh

    from enroll.devices.mock.render import Renderer
    from enroll.devices.mock.sensor import SensorModel
    from enroll.devices.mock.world import camera_pose

    rng = np.random.default_rng([seed, 8])
    L, W, H = config.tote_m
    meshes: list[tuple[str, object, np.ndarray, int]] = []  # name, trimesh mesh, rgb, class
    tote_rgb = np.array([0.55, 0.08, 0.07]) * rng.uniform(0.8, 1.2)  # the ARC's red tote
    floor = trimesh.creation.box([L + 0.8, W + 0.8, 0.01])
    floor.apply_translation([0, 0, -0.005])
    meshes.append(("floor", floor, np.array([0.35, 0.35, 0.33]) * rng.uniform(0.7, 1.2), 0))
    for sx, sy, ex, ey in ((1, 0, 0.01, W), (-1, 0, 0.01, W), (0, 1, L, 0.01), (0, -1, L, 0.01)):
        wall = trimesh.creation.box([ex, ey, H])
        wall.apply_translation([sx * L / 2, sy * W / 2, H / 2])
        meshes.append(("tote", wall, tote_rgb, 1))
    bottom = trimesh.creation.box([L, W, 0.004])
    bottom.apply_translation([0, 0, 0.002])
    meshes.append(("tote", bottom, tote_rgb, 1))
    n_items = int(rng.integers(config.items[0], config.items[1] + 1))
    for _ in range(n_items):
        if rng.random() < 0.6:
            e = rng.uniform([0.03, 0.03, 0.02], [0.16, 0.12, 0.10])
            m = trimesh.creation.box(e)
            z = e[2] / 2
        else:
            r, h = rng.uniform(0.015, 0.05), rng.uniform(0.04, 0.18)
            m = trimesh.creation.cylinder(radius=r, height=h, sections=32)
            if rng.random() < 0.5:  # lying down
                m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
                z = r
            else:
                z = h / 2
        m.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 6.3), [0, 0, 1]))
        xy = rng.uniform([-L / 2 + 0.06, -W / 2 + 0.06], [L / 2 - 0.06, W / 2 - 0.06])
        m.apply_translation([xy[0], xy[1], 0.004 + z + rng.uniform(0, 0.04)])
        meshes.append(("clutter", m, rng.uniform(0.1, 0.9, 3), 2))
    surfaces = [_surface(n, m, c, rng) for n, m, c, _ in meshes]
    cx, cy = (config.width - 1) / 2, (config.height - 1) / 2
    intr = Intrinsics(config.width, config.height, config.fx, config.fx, cx, cy)
    tilt = rng.uniform(*config.tilt_deg)
    T_cam_table = camera_pose(config.height_m, 90.0 - tilt, 0.0)
    light = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.8, 1.4)])
    renderer = Renderer(intr, T_cam_table, surfaces, light, np.array([0.025, 0.0, 0.0]))
    out = renderer.render(0.0, projector=config.noise)
    color, depth = SensorModel(depth_scale=config.depth_scale, noise=config.noise).apply(
        out, np.random.default_rng([seed, 9])
    )
    # labels: the same triangles cast again for geometry ids (the renderer keeps only one mask)
    scene = o3d.t.geometry.RaycastingScene()
    for s in surfaces:
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(s.vertices)),
            o3d.core.Tensor(np.ascontiguousarray(s.triangles)),
        )
    u, v = np.meshgrid(np.arange(config.width), np.arange(config.height))
    d_cam = np.stack([(u - cx) / config.fx, (v - cy) / config.fx, np.ones_like(u, float)], -1)
    T_table_cam = np.linalg.inv(T_cam_table)
    d_t = d_cam.reshape(-1, 3) @ T_table_cam[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_table_cam[:3, 3], d_t.shape), d_t], 1)
    gid = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["geometry_ids"].numpy()
    gid = gid.astype(np.int64).reshape(config.height, config.width)
    hit = gid < len(meshes)
    cls = np.array([c for *_, c in meshes], np.uint16)
    inst = np.array([i - 5 if c == 2 else 0 for i, (*_, c) in enumerate(meshes)], np.uint16)
    label = np.where(hit, cls[np.minimum(gid, len(meshes) - 1)], 0).astype(np.uint16)
    instance = np.where(hit, inst[np.minimum(gid, len(meshes) - 1)], 0).astype(np.uint16)
    meta = {
        "width": config.width,
        "height": config.height,
        "K": intr.K.tolist(),
        "depth_scale": config.depth_scale,
        "classes": {str(k): v for k, v in RENDER_CLASSES.items()},
        "source": f"rendered (seed {seed})",
    }
    return {
        "color.png": color,
        "depth.png": depth,
        "label.png": label,
        "instance.png": instance,
    }, meta


def render_backgrounds(
    root: Path,
    n: int,
    seed: int = 0,
    config: RenderConfig = RenderConfig(),
    progress: Progress | None = None,
) -> list[Path]:
    """Render `n` more tote scenes into <root>/backgrounds/; returns their folders."""
    if n < 1:
        raise InvalidInputError("--n must be at least 1")
    out = []
    with _writing(root, "enroll backgrounds render"):
        start = _next_index(root)
        for i in range(n):
            files, meta = render_scene(config, seed * 1_000_003 + start + i)
            out.append(_write_scene(root, start + i, files, meta))
            if progress is not None:
                progress(i + 1, n)
    return out


def add_backgrounds(
    root: Path,
    images: Sequence[Path],
    labels: str | None = None,
    classes: dict[int, str] | None = None,
    progress: Progress | None = None,
) -> list[Path]:
    """Copy the user's scenes (colour images) in; `labels`: a glob of their label maps, matched
    to the images in sorted order (16- or 8-bit PNG, class per pixel)."""
    import cv2

    images = [Path(p) for p in images]
    if not images:
        raise InvalidInputError("no scene images given")
    lab = sorted(glob.glob(labels)) if labels else []
    lab_set = {Path(p).resolve() for p in lab}
    images = [p for p in images if p.resolve() not in lab_set]
    if labels and len(lab) != len(images):
        raise InvalidInputError(
            f"{len(images)} scene images but {len(lab)} label maps match {labels!r}: "
            "give one label map per image"
        )
    out = []
    with _writing(root, "enroll backgrounds add"):
        start = _next_index(root)
        for i, p in enumerate(images):
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InvalidInputError(f"cannot read image {p}")
            files = {"color.png": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)}
            if lab:
                lm = cv2.imread(lab[i], cv2.IMREAD_UNCHANGED)
                if lm is None or lm.ndim != 2 or lm.shape != bgr.shape[:2]:
                    raise InvalidInputError(
                        f"{lab[i]} is not a one-channel label map of {p}'s size"
                    )
                files["label.png"] = lm.astype(np.uint16)
            meta = {
                "width": bgr.shape[1],
                "height": bgr.shape[0],
                "K": None,
                "depth_scale": 0.001,
                "classes": {str(k): v for k, v in (classes or {}).items()},
                "source": f"added from {p}",
            }
            out.append(_write_scene(root, start + i, files, meta))
            if progress is not None:
                progress(i + 1, len(images))
    return out
