"""A RealSense camera made of software: a `pyrealsense2.software_device` with a depth and a colour
sensor, fed frames from a background thread, so the real librealsense pipeline (syncer, align,
recorder, playback) runs in tests without hardware.

Frames are fed in each sensor's own geometry: depth in the depth camera's, colour in the colour
camera's; the device declares the depth→colour extrinsic so `rs.align` has real work to do.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyrealsense2 as rs

from enroll.devices.base import Intrinsics

SERIAL = "000123456789"
DEPTH_UNITS = 0.000125  # SR300: 1/8 mm
SR300_LIKE = Intrinsics(320, 240, 308.0, 308.0, 159.5, 119.5)  # the SR300's depth lens, halved

# source(i) -> (depth (H, W) uint16 in DEPTH_UNITS, colour (H, W, 3) uint8 RGB), or None to stop
# feeding (as an unplugged camera would).
FrameSource = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]


def _rs_intrinsics(k: Intrinsics) -> rs.intrinsics:
    i = rs.intrinsics()
    i.width, i.height = k.width, k.height
    i.fx, i.fy, i.ppx, i.ppy = k.fx, k.fy, k.cx, k.cy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


@dataclass
class SoftwareCamera:
    """A software RealSense: `device` goes to `RealSenseCamera(..., device=cam.device)`."""

    depth_intrinsics: Intrinsics = SR300_LIKE
    color_intrinsics: Intrinsics = SR300_LIKE
    # Depth→colour translation in metres (no rotation).
    t_color_depth: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fps: int = 30
    serial: str = SERIAL

    def __post_init__(self) -> None:
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "Intel RealSense SR300 (software)")
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.firmware_version, "3.26.1.0")
        dev.register_info(rs.camera_info.product_line, "SR300")
        self.depth_sensor = dev.add_sensor("Depth")
        self.color_sensor = dev.add_sensor("Color")

        d, c = self.depth_intrinsics, self.color_intrinsics
        ds = rs.video_stream()
        ds.type, ds.index, ds.uid = rs.stream.depth, 0, 0
        ds.width, ds.height, ds.fps, ds.bpp, ds.fmt = d.width, d.height, self.fps, 2, rs.format.z16
        ds.intrinsics = _rs_intrinsics(d)
        cs = rs.video_stream()
        cs.type, cs.index, cs.uid = rs.stream.color, 0, 1
        cs.width, cs.height, cs.fps, cs.bpp, cs.fmt = c.width, c.height, self.fps, 3, rs.format.rgb8
        cs.intrinsics = _rs_intrinsics(c)
        self.depth_profile = self.depth_sensor.add_video_stream(ds, True).as_video_stream_profile()
        self.color_profile = self.color_sensor.add_video_stream(cs, True).as_video_stream_profile()
        # The depth sensor declares its units, as a real one does.
        self.depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS)
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        ext.translation = list(self.t_color_depth)
        self.depth_profile.register_extrinsics_to(self.color_profile, ext)
        # Match depth and colour by timestamp into one frameset, as a real camera's syncer does.
        dev.create_matcher(rs.matchers.dlr_c)
        self.device = dev
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.fed = 0

    def push(self, i: int, depth: np.ndarray, color: np.ndarray) -> None:
        """Inject frame `i` of both streams (same timestamp, so the syncer pairs them)."""
        ts = i * 1000.0 / self.fps
        for sensor, profile, pixels, bpp in (
            (self.depth_sensor, self.depth_profile, np.ascontiguousarray(depth, np.uint16), 2),
            (self.color_sensor, self.color_profile, np.ascontiguousarray(color, np.uint8), 3),
        ):
            f = rs.software_video_frame()
            f.pixels = pixels
            f.bpp = bpp
            f.stride = pixels.shape[1] * bpp
            f.timestamp = ts
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = i
            f.profile = profile
            if bpp == 2:
                f.depth_units = DEPTH_UNITS
            sensor.on_video_frame(f)

    def start_feeding(self, source: FrameSource) -> None:
        """Feed source(0), source(1), ... at `fps` from a thread, once both sensors stream."""

        def run() -> None:
            while not self._stop.is_set() and not (
                self.depth_sensor.get_active_streams() and self.color_sensor.get_active_streams()
            ):
                time.sleep(0.002)
            period = 1.0 / self.fps
            t_next = time.monotonic()
            i = 0
            while not self._stop.is_set():
                frame = source(i)
                if frame is None:
                    return
                self.push(i, *frame)
                self.fed = i + 1
                i += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))

        self._stop.clear()
        self._thread = threading.Thread(target=run, name="software-realsense", daemon=True)
        self._thread.start()

    def wait_until_fed(self, timeout_s: float = 5.0) -> None:
        """Block until the source ran out (returned None)."""
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def stop_feeding(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None


# -- a synthetic scene: a tilted plane with a box on it -----------------------------------------


def plane_with_box_depth(k: Intrinsics, box_cols: tuple[int, int] = (110, 200)) -> np.ndarray:
    """(H, W) uint16 depth in DEPTH_UNITS: a plane 0.9-1.1 m tilted along y, and a box face at
    0.7 m covering columns `box_cols` and the middle rows."""
    v = np.arange(k.height, dtype=np.float64)[:, None]
    z = np.broadcast_to(0.9 + 0.2 * v / (k.height - 1), (k.height, k.width)).copy()
    z[k.height // 4 : 3 * k.height // 4, box_cols[0] : box_cols[1]] = 0.7
    return np.round(z / DEPTH_UNITS).astype(np.uint16)


def index_color(k: Intrinsics, i: int) -> np.ndarray:
    """(H, W, 3) uint8: a gradient with the frame index written in the top-left 4x4 block."""
    u = np.arange(k.width)[None, :]
    v = np.arange(k.height)[:, None]
    img = np.zeros((k.height, k.width, 3), np.uint8)
    img[..., 0] = (u * 255 // max(1, k.width - 1)).astype(np.uint8)
    img[..., 1] = (v * 255 // max(1, k.height - 1)).astype(np.uint8)
    img[..., 2] = 128
    img[:4, :4] = (i % 256, (i // 256) % 256, 7)
    return img


def frame_index(color: np.ndarray) -> int:
    """The index written by `index_color`."""
    return int(color[0, 0, 0]) + 256 * int(color[0, 0, 1])


def record(path: str, cam: SoftwareCamera, frames: "list[tuple[np.ndarray, np.ndarray]]") -> None:
    """Record `frames` (depth, colour) of `cam` into the librealsense file `path` (.db3: the
    format pyrealsense2 2.59 writes), through a pipeline with `enable_record_to_file`."""
    pipe = rs.pipeline(rs.context())
    pipe.set_device(cam.device)
    cfg = rs.config()
    d, c = cam.depth_intrinsics, cam.color_intrinsics
    cfg.enable_stream(rs.stream.depth, d.width, d.height, rs.format.z16, cam.fps)
    cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, cam.fps)
    cfg.enable_record_to_file(str(path))
    pipe.start(cfg)
    try:
        for i, (depth, color) in enumerate(frames):
            cam.push(i, depth, color)
            # Wait for the frameset so the recorder has written it before the next one comes.
            pipe.wait_for_frames(2000)
    finally:
        pipe.stop()
