"""The SR300-like sensor model on synthetic ideal renders."""

from __future__ import annotations

import numpy as np
import pytest

from enroll.devices.mock.render import RenderOutput
from enroll.devices.mock.sensor import SensorModel

H, W = 120, 160


def _flat(z: float, **over: np.ndarray) -> RenderOutput:
    fields = {
        "depth_m": np.full((H, W), z, np.float32),
        "radiance": np.full((H, W, 3), 0.2, np.float32),
        "albedo_lum": np.full((H, W), 0.2, np.float32),
        "specular": np.zeros((H, W), bool),
        "cos_incidence": np.ones((H, W), np.float32),
        "object_mask": np.zeros((H, W), bool),
        "projector_visible": np.ones((H, W), bool),
    }
    fields.update(over)
    return RenderOutput(**fields)


def test_depth_noise_grows_with_distance_squared() -> None:
    sensor = SensorModel()
    rng = np.random.default_rng(0)
    stds = []
    for z in (0.5, 1.0):
        _, depth = sensor.apply(_flat(z), rng)
        d = depth[depth > 0] * sensor.depth_scale
        assert abs(np.median(d) - z) < 2e-4
        stds.append(np.std(d))
    assert stds[0] == pytest.approx(0.001, rel=0.1)  # ~1 mm at 0.5 m
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.15)


def test_ideal_sensor_is_exact_and_quantised() -> None:
    sensor = SensorModel(noise=False)
    z = np.linspace(0.3, 1.2, H * W, dtype=np.float32).reshape(H, W)
    color, depth = sensor.apply(_flat(0.5, depth_m=z), np.random.default_rng(0))
    assert np.abs(depth * sensor.depth_scale - z).max() <= sensor.depth_scale / 2 + 1e-7
    assert (color == color[0, 0]).all()  # no noise, no jitter


def test_depth_is_lost_where_structured_light_fails() -> None:
    sensor = SensorModel()
    dark = np.full((H, W), 0.2, np.float32)
    dark[:, :40] = 0.002  # black
    cos = np.ones((H, W), np.float32)
    cos[:, 40:80] = np.cos(np.radians(85.0))  # grazing
    spec = np.zeros((H, W), bool)
    spec[:, 80:120] = True  # shiny
    z = np.full((H, W), 0.5, np.float32)
    z[60:, 120:] = 0.6  # a 10 cm step
    _, depth = sensor.apply(
        _flat(0.5, albedo_lum=dark, cos_incidence=cos, specular=spec, depth_m=z),
        np.random.default_rng(1),
    )
    assert (depth[:, :40] == 0).all()
    assert (depth[:, 40:80] == 0).all()
    assert (depth[:, 80:120] == 0).mean() > 0.9
    assert (depth[59:61, 125:] == 0).all()  # both sides of the step
    assert (depth[10:50, 125:] > 0).mean() > 0.98  # plain surface: only rare speckle


def test_colour_noise_and_exposure_jitter_are_small() -> None:
    sensor = SensorModel()
    a, _ = sensor.apply(_flat(0.5), np.random.default_rng(2))
    b, _ = sensor.apply(_flat(0.5), np.random.default_rng(3))
    assert not np.array_equal(a, b)
    assert abs(a.astype(float).mean() - b.astype(float).mean()) < 8  # exposure jitter ~1.5 %
    assert 0.5 < a.astype(float).std() < 4  # a couple of levels of sensor noise
