"""Small simulated rigs, quick enough for many tests."""

from __future__ import annotations

from enroll.devices.base import Intrinsics

# 320x240 keeps rendering cheap; the lens is the mock's SR300-like one scaled down.
SMALL = Intrinsics(320, 240, 307.5, 307.5, 159.5, 119.5)
