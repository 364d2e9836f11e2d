"""The simulated SR300: renders the shared world on each read(), unkind right after a change.

A real camera streams into a queue, and the plate takes a moment to stop: after the plate moves
(or the stage changes what is on it) the first frame read is *stale*, the one queued before the
change: the scene as it was (the last frame delivered again, with its timestamp, when that was
taken just before the change; else the plate rendered where it stood before its move; else, when
the stage has replaced what stood there since, the last frame delivered). After a plate move the
next is *motion-blurred*, exposed over the last `turntable_speed_rad_s / fps` of the move. Only
then do settled frames come. Capture and calibration must read past them (`enroll.capture.settle`).
The ground truth always describes the frame last returned: the stale frame keeps the old truth,
the blurred one has the mid-exposure angle.
"""

from __future__ import annotations

import math

from enroll.devices.base import GroundTruth, RGBDFrame
from enroll.devices.mock.config import CAMERA_DISTANCE_M
from enroll.devices.mock.world import MockWorld
from enroll.errors import DeviceDisconnectedError, DeviceError


class MockCamera:
    """A GroundTruthCamera over a MockWorld. Frame k's noise is seeded by (seed, k)."""

    def __init__(self, world: MockWorld) -> None:
        self.world = world
        self._connected = False
        self._frames = 0
        self._last: tuple[RGBDFrame, GroundTruth] | None = None
        self._seen_changes = world.changes
        self._shown = -1  # world.changes when the scene in the last frame delivered was rendered
        self._pending: list[str] = []  # what the next reads deliver before settled frames

    def connect(self) -> None:
        self._connected = True

    def read(self) -> RGBDFrame:
        """The next (H, W) frame; raises DeviceDisconnectedError after `disconnect_after_frames`."""
        if not self._connected:
            raise DeviceError("mock camera is not connected; call connect() first")
        limit = self.world.config.disconnect_after_frames
        if limit is not None and self._frames >= limit:
            self._connected = False
            raise DeviceDisconnectedError(
                f"mock camera disconnected after {limit} frames (as configured)"
            )
        world = self.world
        if world.changes != self._seen_changes:
            self._seen_changes = world.changes
            self._pending = ["stale"] if self._last is not None else []
            if world.last_move is not None:
                self._pending.append("blurred")
        kind = self._pending.pop(0) if self._pending else "settled"
        self._frames += 1
        if kind == "stale":
            assert self._last is not None
            if self._shown == world.changes - 1 or world.last_move is None:
                return self._last[0]  # already queued: no render, no time passes
            # nothing was delivered at the last stop: the queue holds the plate standing there
            self._last = world.render(self._frames - 1, (world.last_move[0],))
        else:
            exposure = self._exposure() if kind == "blurred" else ()
            self._last = world.render(self._frames - 1, exposure)
        self._shown = world.changes - (kind == "stale")
        return self._last[0]

    def _exposure(self) -> tuple[float, float]:
        """Two plate angles spanning the last frame period of the move (a short blur)."""
        cfg = self.world.config
        assert self.world.last_move is not None
        start, stop = self.world.last_move
        sweep = min(abs(stop - start), cfg.turntable_speed_rad_s / cfg.fps)
        return (stop - math.copysign(sweep, stop - start), stop)

    def ground_truth(self) -> GroundTruth:
        """The truth about the last frame read()."""
        if self._last is None:
            raise DeviceError("mock camera has not read a frame yet")
        return self._last[1]

    def close(self) -> None:
        self._connected = False

    def describe(self) -> dict[str, str]:
        cfg = self.world.config
        k = cfg.intrinsics
        return {
            "backend": "mock",
            "model": "simulated SR300",
            # moved, the camera needs calibrating again: say so through the serial, which
            # rig.json checks (a real camera cannot tell it was moved)
            "serial": f"mock-{cfg.seed}"
            if cfg.camera_distance_m == CAMERA_DISTANCE_M
            else f"mock-{cfg.seed}-at-{cfg.camera_distance_m:g}m",
            "firmware": "sim",
            "seed": str(cfg.seed),
            "object": self.world.object_name,
            "resolution": f"{k.width}x{k.height}",
            "noise": str(cfg.noise),
        }
