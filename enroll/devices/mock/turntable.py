"""The simulated turntable: a plate that moves instantly (or in real time) with an encoder."""

from __future__ import annotations

import math
import time

import numpy as np

from enroll.devices.mock.world import MockWorld
from enroll.errors import DeviceError, DeviceTimeoutError


class MockTurntable:
    """A Turntable over a MockWorld.

    The plate stops at the goal plus a small seeded settle error; the encoder reports that angle
    quantised to `encoder_ticks_per_rev` plus noise. Motion takes |Δ| / speed of simulated time
    (slept for real when `realtime`); a move longer than `timeout_s`, or crossing `stall_at_rad`,
    stops short and raises DeviceTimeoutError with the angle reached.
    """

    def __init__(self, world: MockWorld) -> None:
        self.world = world
        self._connected = False
        self._moves = 0
        self._measured = self._measure(world.true_angle)
        self._blocked_dir = 0.0  # direction of travel the stall blocks once stalled there

    def connect(self) -> None:
        self._connected = True

    def home(self) -> None:
        self.rotate_to(0.0)

    def rotate_to(self, angle_rad: float, timeout_s: float = 10.0) -> float:
        """Turn to `angle_rad` (unwrapped radians); returns the measured angle."""
        if not self._connected:
            raise DeviceError("mock turntable is not connected; call connect() first")
        cfg = self.world.config
        start = self.world.true_angle
        goal = float(angle_rad)
        direction = math.copysign(1.0, goal - start) if goal != start else 0.0
        stop, reason = goal, ""
        stall = cfg.stall_at_rad
        if stall is not None and direction != 0.0:
            at_stall = abs(start - stall) < 1e-9
            ahead = (stall - start) * direction > 0 and (goal - stall) * direction >= 0
            if ahead or (at_stall and direction == self._blocked_dir):
                stop, reason = stall, "stalled"
        max_travel = cfg.turntable_speed_rad_s * timeout_s
        if abs(stop - start) > max_travel:
            stop, reason = start + direction * max_travel, f"did not arrive within {timeout_s:g} s"
        travel_s = abs(stop - start) / cfg.turntable_speed_rad_s
        if cfg.realtime and travel_s > 0:
            time.sleep(travel_s)
        self.world.clock_s += travel_s
        self._moves += 1
        rng = np.random.default_rng([cfg.seed, 2, self._moves])
        if reason:
            self.world.true_angle = stop
            self._blocked_dir = direction if reason == "stalled" else 0.0
            self._measured = self._measure(stop, rng)
            raise DeviceTimeoutError(
                f"mock turntable {reason}: reached {math.degrees(self._measured):.2f} deg "
                f"of {math.degrees(goal):.2f} deg"
            )
        self._blocked_dir = 0.0
        self.world.true_angle = goal + cfg.settle_noise_rad * float(rng.standard_normal())
        self._measured = self._measure(self.world.true_angle, rng)
        return self._measured

    def angle(self) -> float:
        return self._measured

    def close(self) -> None:
        self._connected = False

    def describe(self) -> dict[str, str]:
        cfg = self.world.config
        return {
            "backend": "mock",
            "model": "simulated turntable",
            "serial": f"mock-{cfg.seed}",
            "firmware": "sim",
            "seed": str(cfg.seed),
            "encoder_ticks_per_rev": str(cfg.encoder_ticks_per_rev),
        }

    def _measure(self, true_angle: float, rng: np.random.Generator | None = None) -> float:
        cfg = self.world.config
        tick = 2.0 * math.pi / cfg.encoder_ticks_per_rev
        noise = 0.0 if rng is None else cfg.encoder_noise_rad * float(rng.standard_normal())
        return round((true_angle + noise) / tick) * tick
