"""The mock rig's configuration: one frozen record, everything deterministic for its seed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from enroll.devices.base import Intrinsics

# The SR300's colour stream at 640x480 (fx = fy ~ 615 px), depth aligned to it.
SR300_COLOR_640x480 = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=319.5, cy=239.5)
# Its IR camera's depth stream at 640x480: about 68 x 54 degrees (a real unit reports fx = fy =
# 473 px, principal point (310.2, 245.3)).
SR300_DEPTH_640x480 = Intrinsics(width=640, height=480, fx=473.0, fy=473.0, cx=310.2, cy=245.3)
# A plausible small colour lens (Brown–Conrady k1, k2, p1, p2, k3: 4-5 px of barrel at the
# corners of 640x480). A real SR300 reports no colour distortion through librealsense (its colour
# stream's coefficients are all 0), so the simulated SR300 has none unless asked for this.
COLOR_LENS_DISTORTION = (-0.055, 0.065, 3e-4, -2e-4, 0.0)
# Where the simulated camera stands from the point it looks at: the demo objects (up to a 26 cm
# roll standing) fit in view. An object a few centimetres across wants it nearer.
CAMERA_DISTANCE_M = 0.55


@dataclass(frozen=True)
class MockRigConfig:
    """A simulated turntable rig.

    object: demo object name (see DEMO_OBJECTS); ignored when `model` is given.
    model: a textured mesh file (OBJ/PLY/GLB, metres) to put on the plate instead.
    noise: False gives an ideal sensor (exact depth wherever a surface is hit, clean colour).
    camera_distance_m / camera_elevation_deg / camera_target_height_m: the camera looks down at
    the point of the axis camera_target_height_m above the plate, from this far and this steep;
    aimed above the plate, as one sets up a real rig, so a 26 cm roll standing upright fits.
    encoder_noise_rad: std of the plate encoder's error on top of its 4096-tick quantisation.
    backlash_rad: lost motion in the gearing between the motor and the plate (the encoder reads
    the plate, so it sees where the plate stopped; see MockTurntable).
    stop_short_rad: (min, max) of how far short of the goal the motor stops (seeded, uniform):
    the position loop's deadband against friction; a goal within max of the motor is not moved to.
    disconnect_after_frames: the camera raises DeviceDisconnectedError after this many reads.
    stall_at_rad: a rotation crossing this (unwrapped) angle stops there with DeviceTimeoutError.
    realtime: rotate_to sleeps as long as the simulated motion takes.
    light_position_m: point light in the table frame.
    backdrop_rgb: the cloth behind the plate, sRGB in [0, 1] (mottled around this colour).
    projector_offset_m: the IR projector in the camera frame (its shadows have no depth).

    With `noise` (a real sensor's unkindness; none of it changes the ground truth):
    ir_offset_m: the IR camera's centre in the colour camera frame; depth is seen from there and
    registered to colour (occlusion shadows, edges off by a pixel). None: from the colour camera.
    ir_intrinsics: of the IR camera (None: the SR300's 640x480 depth stream, scaled down with a
    colour image narrower than 640). color_distortion: the colour lens's Brown–Conrady (k1, k2,
    p1, p2, k3; none, as a real SR300 reports; COLOR_LENS_DISTORTION is a plausible lens): the
    colour is rendered through it and frames are undistorted before they are returned. flying_pixel_fraction: of
    the pixels at depth edges, this many get a depth between the two sides instead of none.
    lighting_drift: lamp, room light and exposure drift with the clock (see lighting.py).
    handling_s: simulated seconds a placement of the object or board takes (the clock runs).
    Always (the rig's mechanics): plate_tilt_deg / plate_runout_m: the plate's top is tilted
    against the axis, its centre off it (what stands on it wobbles with it); plate_marks: it is
    scuffed and stained, so the empty plate looks different at each angle.
    """

    object: str = "epsom_salts"
    model: Path | None = None
    seed: int = 0
    intrinsics: Intrinsics = SR300_COLOR_640x480
    depth_scale: float = 0.000125
    noise: bool = True
    camera_distance_m: float = CAMERA_DISTANCE_M
    camera_elevation_deg: float = 35.0
    camera_target_height_m: float = 0.08
    encoder_noise_rad: float = 0.0001
    backlash_rad: float = math.radians(0.6)
    stop_short_rad: tuple[float, float] = (math.radians(0.2), math.radians(0.7))
    encoder_ticks_per_rev: int = 4096
    turntable_speed_rad_s: float = 1.5
    disconnect_after_frames: int | None = None
    stall_at_rad: float | None = None
    realtime: bool = False
    fps: float = 30.0
    placement_jitter_m: float = 0.015
    light_position_m: tuple[float, float, float] = (0.30, -0.40, 0.90)
    backdrop_rgb: tuple[float, float, float] = (0.33, 0.47, 0.52)
    projector_offset_m: tuple[float, float, float] = (0.025, 0.0, 0.0)
    ir_offset_m: tuple[float, float, float] | None = (-0.025, 0.0, 0.0)
    ir_intrinsics: Intrinsics | None = None
    color_distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    flying_pixel_fraction: float = 0.2
    lighting_drift: bool = True
    handling_s: float = 10.0
    plate_tilt_deg: float = 0.15
    plate_runout_m: float = 0.0005
    plate_marks: bool = True
