"""Bilinear / nearest sampling against per-point Python loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax import ops
from mvpose_jax.ops import bilinear_sample, nearest_sample


def loop_bilinear(image, pts, invalid_value):
    h, w = image.shape[:2]
    flat = pts.reshape(-1, 2)
    extra = image.shape[2:]
    vals = np.zeros((len(flat),) + extra)
    valid = np.zeros(len(flat), bool)
    for k, (u, v) in enumerate(flat):
        if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            continue
        acc = np.zeros(extra)
        ok = True
        for yy in {math.floor(v), math.ceil(v)}:
            for xx in {math.floor(u), math.ceil(u)}:
                wt = (1 - abs(v - yy)) * (1 - abs(u - xx))
                if wt <= 0:
                    continue
                pix = image[yy, xx].astype(np.float64)
                if invalid_value is not None and np.any(image[yy, xx] == invalid_value):
                    ok = False
                acc = acc + wt * pix
        if ok:
            vals[k] = acc
            valid[k] = True
    return vals.reshape(pts.shape[:-1] + extra), valid.reshape(pts.shape[:-1])


def loop_nearest(image, pts, invalid_value):
    h, w = image.shape[:2]
    flat = pts.reshape(-1, 2)
    extra = image.shape[2:]
    vals = np.zeros((len(flat),) + extra, image.dtype)
    valid = np.zeros(len(flat), bool)
    for k, (u, v) in enumerate(flat):
        if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            continue
        pix = image[int(math.floor(v + 0.5)), int(math.floor(u + 0.5))]
        if invalid_value is not None and np.any(pix == invalid_value):
            continue
        vals[k] = pix
        valid[k] = True
    return vals.reshape(pts.shape[:-1] + extra), valid.reshape(pts.shape[:-1])


def random_points(rng, h, w, shape):
    pts = np.stack(
        [rng.uniform(-1.5, w + 0.5, shape), rng.uniform(-1.5, h + 0.5, shape)], -1
    ).astype(np.float32)
    # Exact pixel centres and borders, which exercise the zero-weight rule.
    flat = pts.reshape(-1, 2)
    n = len(flat) // 4
    flat[:n, 0] = rng.integers(0, w, n)
    flat[:n, 1] = rng.integers(0, h, n)
    flat[n, :] = [w - 1, h - 1]
    flat[n + 1, :] = [0, 0]
    flat[n + 2, :] = [np.nan, 1.0]
    return flat.reshape(pts.shape)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("channels", [None, 3])
@pytest.mark.parametrize("invalid_value", [None, 0])
def test_bilinear_matches_loop(seed, channels, invalid_value):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 9)), int(rng.integers(1, 9))
    shape = (h, w) if channels is None else (h, w, channels)
    image = rng.integers(0, 4, shape).astype(np.uint16)
    pts = random_points(rng, h, w, (5, 8))
    vals, valid = bilinear_sample(image, pts, invalid_value=invalid_value)
    exp_vals, exp_valid = loop_bilinear(image, pts.astype(np.float64), invalid_value)
    np.testing.assert_array_equal(np.asarray(valid), exp_valid)
    assert vals.dtype == jnp.float32 and not np.isnan(np.asarray(vals)).any()
    np.testing.assert_allclose(np.asarray(vals), exp_vals, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("channels", [None, 2])
@pytest.mark.parametrize("invalid_value", [None, 0])
def test_nearest_matches_loop(seed, channels, invalid_value):
    rng = np.random.default_rng(50 + seed)
    h, w = int(rng.integers(1, 9)), int(rng.integers(1, 9))
    shape = (h, w) if channels is None else (h, w, channels)
    image = rng.integers(0, 4, shape).astype(np.uint16)
    pts = random_points(rng, h, w, (7, 6))
    vals, valid = nearest_sample(image, pts, invalid_value=invalid_value)
    exp_vals, exp_valid = loop_nearest(image, pts, invalid_value)
    np.testing.assert_array_equal(np.asarray(valid), exp_valid)
    assert vals.dtype == image.dtype
    np.testing.assert_array_equal(np.asarray(vals), exp_vals)


def test_bilinear_interpolates_linear_functions_exactly():
    h, w = 6, 9
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    image = 2.0 * xx - 3.0 * yy + 1.0
    pts = np.array([[0.25, 0.5], [7.75, 4.5], [8.0, 5.0], [3.0, 2.0]], np.float32)
    vals, valid = bilinear_sample(image, pts)
    assert np.asarray(valid).all()
    np.testing.assert_allclose(np.asarray(vals), 2 * pts[:, 0] - 3 * pts[:, 1] + 1, rtol=1e-6)


def test_vmap_and_no_retrace():
    rng = np.random.default_rng(1)
    images = rng.random((3, 5, 7)).astype(np.float32)
    pts = rng.uniform(0, 4, (3, 10, 2)).astype(np.float32)
    vals, valid = jax.vmap(bilinear_sample)(images, pts)
    for i in range(3):
        v, ok = bilinear_sample(images[i], pts[i])
        np.testing.assert_allclose(np.asarray(vals[i]), np.asarray(v), rtol=1e-6)
    bilinear_sample(images[0], pts[0], invalid_value=0)
    before = ops.trace_counts()
    for i in range(3):
        bilinear_sample(images[i], pts[i], invalid_value=0)
        nearest_sample(images[i], pts[i])
    nearest_sample(images[0], pts[0])
    after = ops.trace_counts()
    assert after["bilinear_sample"] == before["bilinear_sample"]
    assert after["nearest_sample"] - before.get("nearest_sample", 0) <= 1


def test_bad_input():
    img = np.zeros((4, 5), np.float32)
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 2\)"):
        bilinear_sample(img, np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="image must have shape"):
        nearest_sample(np.zeros(5), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="invalid_value must not be NaN"):
        bilinear_sample(img, np.zeros((3, 2)), invalid_value=float("nan"))
    with pytest.raises(ValueError, match="invalid_value must be a number"):
        bilinear_sample(img, np.zeros((3, 2)), invalid_value="0")
