"""Kinect-like sensor model: each effect against its definition."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs.synthetic import get_config
from mvpose_jax.data.synthetic import sensor as SE

FLAGS = (
    "noise",
    "quantize",
    "edge_holes",
    "shadow_holes",
    "grazing_holes",
    "dark_holes",
    "range_limit",
)


def _depth(z, only=(), **overrides):
    cfg = get_config().sensor
    for f in FLAGS:
        cfg.depth[f] = f in only
    for k, v in overrides.items():
        cfg.depth[k] = v
    st = SE.sensor_statics(cfg)
    z = jnp.asarray(z, jnp.float32)
    ones = jnp.ones_like(z)
    out = SE.depth_model(
        jax.random.key(0),
        z,
        ones,
        ones,
        0 * ones,
        jnp.full((z.shape[0],), 540.0),
        flags=st["dflags"],
        params=st["dparams"],
    )
    return np.asarray(out).astype(np.float64)


def test_all_effects_off_is_rounding():
    z = np.random.default_rng(0).uniform(600, 6000, (2, 20, 30))
    np.testing.assert_array_equal(_depth(z), np.round(z))


def test_projector_shadow_band():
    z = np.full((1, 8, 80), 3000.0)
    z[:, :, 40:50] = 1500.0
    out = _depth(z, only=("shadow_holes",), shadow_max_px=10.0)
    # f b (1/1500 - 1/3000) = 13.5 px > 10: the 10 columns left of the block are shadowed.
    assert np.all(out[:, :, 30:40] == 0)
    assert np.all(out[:, :, :30] == 3000) and np.all(out[:, :, 40:] > 0)
    z2 = np.full((1, 8, 80), 3000.0)
    z2[:, :, 40:50] = 2800.0  # 0.97 px of disparity: no shadow column
    assert np.all(_depth(z2, only=("shadow_holes",)) > 0)


def test_noise_grows_with_square_of_depth():
    z = np.concatenate([np.full((1, 100, 100), 2000.0), np.full((1, 100, 100), 4000.0)])
    out = _depth(z, only=("noise",))
    sd = (out - z).reshape(2, -1).std(1)
    np.testing.assert_allclose(sd, 1.5e-6 * np.array([2000.0, 4000.0]) ** 2, rtol=0.1)
    assert abs((out - z).mean()) < 1.0


def test_disparity_quantisation():
    z = np.linspace(800, 5000, 600).reshape(1, 20, 30)
    out = _depth(z, only=("quantize",))
    fb = 540.0 * 75.0
    d = fb / out * 8.0
    # Output depths sit on the 1/8-pixel disparity grid (up to the final mm rounding).
    step = fb / out**2 * 8.0
    assert np.all(np.abs(d - np.round(d)) <= 0.5 * step * (1 + 1e-3))
    assert np.all(np.abs(out - z) <= z**2 / (fb * 8.0) / 2 + 1.0)


def test_range_and_edge_holes():
    z = np.full((1, 10, 10), 7000.0)
    z[:, :, :5] = 400.0
    z[:, 0, 0] = 0.0
    assert np.all(_depth(z, only=("range_limit",)) == 0)
    z = np.full((1, 16, 16), 3000.0)
    z[:, :, 8:] = 1500.0
    out = _depth(z, only=("edge_holes",), edge_prob=1.0)
    assert np.all(out[:, :, 7:9] == 0)
    assert np.all(out[:, :, :7] == 3000) and np.all(out[:, :, 9:] == 1500)


def test_color_model():
    cfg = get_config().sensor
    color = jnp.full((3, 40, 50, 3), 0.25, jnp.float32)
    cfg.color.enabled = False
    st = SE.sensor_statics(cfg)
    key = jax.random.key(1)
    zero = jnp.zeros((3, 40, 50))
    off, _ = SE.sense(key, color, zero, zero, zero, zero, jnp.full((3,), 540.0), **st)
    np.testing.assert_array_equal(np.asarray(off), round(float(SE.gamma_encode(0.25)) * 255))
    cfg.color.enabled = True
    cfg.color.exposure = False
    cfg.color.blur = False
    st = SE.sensor_statics(cfg)
    on, _ = SE.sense(key, color, zero, zero, zero, zero, jnp.full((3,), 540.0), **st)
    diff = np.asarray(on).astype(float) / 255 - float(SE.gamma_encode(0.25))
    assert abs(diff.mean()) < 2e-3
    assert diff.std() == pytest.approx(0.015, rel=0.15)
    x = np.linspace(0.03, 1, 200)
    np.testing.assert_allclose(np.asarray(SE.gamma_encode(x)), x ** (1 / 2.2), atol=0.011)
