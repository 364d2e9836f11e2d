"""An SR300-like RGB-D sensor: turns an ideal render into the images the camera would deliver.

Depth (aligned to colour, uint16 in `depth_scale` units) is lost where a structured-light camera
loses it: dark (low IR albedo) and shiny surfaces, grazing angles, depth discontinuities, points
the projector does not light, out of range. It is noisy with sigma growing as z². Colour gets a
slight optics blur, a per-frame exposure and white-balance jitter and signal-dependent noise.
With `noise=False` the sensor is ideal: exact depth wherever a surface was hit, noise-free colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from enroll.devices.mock.render import RenderOutput


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the simulated SR300 (defaults follow the datasheet's rough figures)."""

    depth_scale: float = 0.000125
    noise: bool = True
    depth_sigma_at_half_m: float = 0.001  # ~1 mm at 0.5 m, grows with z²
    min_range_m: float = 0.2
    max_range_m: float = 1.5
    dark_lum_lo: float = 0.006  # linear albedo luminance: below lo never any depth...
    dark_lum_hi: float = 0.02  # ...above hi always; in between some
    grazing_deg_lo: float = 72.0  # incidence angle where depth starts to fail...
    grazing_deg_hi: float = 80.0  # ...and beyond which it is always lost
    specular_loss: float = 0.97  # fraction of shiny pixels without depth
    edge_jump_m: float = 0.008  # depth step (plus 2% of z) that counts as an edge
    speckle_loss: float = 0.002  # random isolated holes
    color_sigma: float = 1.5 / 255.0
    exposure_jitter: float = 0.015
    blur_sigma_px: float = 0.6

    def apply(self, r: RenderOutput, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(color (H, W, 3) uint8 RGB, depth (H, W) uint16) from an ideal render."""
        return self._color(r.radiance, rng), self._depth(r, rng)

    def _color(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        lin = radiance
        if self.noise:
            gain = 1.0 + self.exposure_jitter * rng.standard_normal()
            wb = 1.0 + 0.004 * rng.standard_normal(3)
            lin = (
                cv2.GaussianBlur(lin, (0, 0), self.blur_sigma_px)
                * np.float32(gain)
                * wb.astype(np.float32)
            )
        srgb = cv2.pow(
            np.clip(lin, 0.0, 1.0).astype(np.float32), 1.0 / 2.2
        )  # SIMD, unlike np.power
        if self.noise:
            sigma = self.color_sigma * (0.6 + 0.8 * np.sqrt(srgb))
            srgb = srgb + sigma * rng.standard_normal(srgb.shape, dtype=np.float32)
        return np.clip(srgb * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def _depth(self, r: RenderOutput, rng: np.random.Generator) -> np.ndarray:
        z = r.depth_m.astype(np.float64)
        valid = np.isfinite(z)
        if self.noise:
            h, w = z.shape
            u = rng.random((4, h, w), dtype=np.float32)
            valid &= (z >= self.min_range_m) & (z <= self.max_range_m)
            dark = np.clip(
                (self.dark_lum_hi - r.albedo_lum) / (self.dark_lum_hi - self.dark_lum_lo), 0, 1
            )
            valid &= u[0] >= dark
            inc = np.degrees(np.arccos(np.clip(r.cos_incidence, 0.0, 1.0)))
            steep = np.clip(
                (inc - self.grazing_deg_lo) / (self.grazing_deg_hi - self.grazing_deg_lo), 0, 1
            )
            valid &= u[1] >= steep
            valid &= ~(r.specular & (u[2] < self.specular_loss))
            valid &= r.projector_visible
            valid &= u[3] >= self.speckle_loss
            valid &= ~self._edges(z)
            sigma = self.depth_sigma_at_half_m * (np.where(valid, z, 0.0) / 0.5) ** 2
            z = z + sigma * rng.standard_normal(z.shape)
        units = np.where(valid, np.round(np.where(valid, z, 0.0) / self.depth_scale), 0.0)
        return np.clip(units, 0, 65535).astype(np.uint16)

    def _edges(self, z: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels next to a depth jump (the stereo matcher fails there)."""
        zf = np.where(np.isfinite(z), z, 10.0).astype(np.float32)
        k = np.ones((3, 3), np.uint8)
        spread = cv2.dilate(zf, k) - cv2.erode(zf, k)
        return spread > (self.edge_jump_m + 0.02 * zf)
