"""The simulated SR300: renders the shared world on each read()."""

from __future__ import annotations

from enroll.devices.base import GroundTruth, RGBDFrame
from enroll.devices.mock.world import MockWorld
from enroll.errors import DeviceDisconnectedError, DeviceError


class MockCamera:
    """A GroundTruthCamera over a MockWorld. Frame k's noise is seeded by (seed, k)."""

    def __init__(self, world: MockWorld) -> None:
        self.world = world
        self._connected = False
        self._frames = 0
        self._last_gt: GroundTruth | None = None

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
        frame, gt = self.world.render(self._frames)
        self._frames += 1
        self._last_gt = gt
        return frame

    def ground_truth(self) -> GroundTruth:
        """The truth about the last frame read()."""
        if self._last_gt is None:
            raise DeviceError("mock camera has not read a frame yet")
        return self._last_gt

    def close(self) -> None:
        self._connected = False

    def describe(self) -> dict[str, str]:
        cfg = self.world.config
        k = cfg.intrinsics
        return {
            "backend": "mock",
            "model": "simulated SR300",
            "serial": f"mock-{cfg.seed}",
            "firmware": "sim",
            "seed": str(cfg.seed),
            "object": self.world.object_name,
            "resolution": f"{k.width}x{k.height}",
            "noise": str(cfg.noise),
        }
