"""Generalized distance transforms against their O(n^2) definition and scipy's EDT."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi

from mvpose_jax import ops
from mvpose_jax.ops import distance_transform_1d, distance_transform_2d


def brute_1d(f, a, b):
    n = f.shape[-1]
    p = np.arange(n)
    d = (p[:, None] - p[None, :]).astype(np.float64)
    with np.errstate(invalid="ignore"):
        scores = f[..., None, :].astype(np.float64) - a * d * d - b * d
    return scores.max(-1)


def brute_2d(f, a, b):
    h, w = f.shape[-2:]
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.full(f.shape, -np.inf)
    for y in range(h):
        for x in range(w):
            dy, dx = (y - yy).astype(np.float64), (x - xx).astype(np.float64)
            cost = a[0] * dy * dy + b[0] * dy + a[1] * dx * dx + b[1] * dx
            out[..., y, x] = (f.astype(np.float64) - cost).reshape(*f.shape[:-2], -1).max(-1)
    return out


def random_lines(rng, shape):
    f = (rng.standard_normal(shape) * 4).astype(np.float32)
    f[rng.random(shape) < 0.3] = -np.inf
    return f


def assert_close_with_inf(got, exp, tol=1e-4):
    got = np.asarray(got)
    np.testing.assert_array_equal(np.isneginf(got), np.isneginf(exp))
    fin = np.isfinite(exp)
    np.testing.assert_allclose(got[fin], exp[fin], rtol=tol, atol=tol)


@pytest.mark.parametrize("method", ["dense", "envelope"])
@pytest.mark.parametrize("seed", range(6))
def test_1d_matches_definition(seed, method):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 24))
    f = random_lines(rng, (5, n))
    f[0] = -np.inf
    f[1] = 2.5  # constant line
    a = float(rng.uniform(0.05, 3.0))
    b = float(rng.uniform(-3.0, 3.0))
    val, arg = distance_transform_1d(f, a, b, return_argmax=True, method=method)
    exp = brute_1d(f, a, b)
    assert_close_with_inf(val, exp)
    arg = np.asarray(arg)
    assert arg.dtype == np.int32 and arg.shape == f.shape
    p = np.arange(n)
    d = (p - arg).astype(np.float64)
    at = np.take_along_axis(f.astype(np.float64), arg, -1) - a * d * d - b * d
    fin = np.isfinite(exp)
    np.testing.assert_allclose(at[fin], exp[fin], rtol=1e-4, atol=1e-4)
    assert np.all(arg[0] == 0)


@pytest.mark.parametrize("seed", range(4))
def test_2d_matches_definition_with_argmax(seed):
    rng = np.random.default_rng(10 + seed)
    h, w = int(rng.integers(1, 8)), int(rng.integers(1, 9))
    f = random_lines(rng, (2, h, w))
    a = (float(rng.uniform(0.1, 2)), float(rng.uniform(0.1, 2)))
    b = (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)))
    exp = brute_2d(f, a, b)
    for method in ("dense", "envelope"):
        val, (iy, ix) = distance_transform_2d(f, a, b, return_argmax=True, method=method)
        assert_close_with_inf(val, exp)
        yy, xx = np.mgrid[0:h, 0:w]
        dy, dx = (yy - np.asarray(iy)).astype(np.float64), (xx - np.asarray(ix)).astype(np.float64)
        src = np.take_along_axis(
            f.reshape(2, -1), (np.asarray(iy) * w + np.asarray(ix)).reshape(2, -1), -1
        )
        at = src.reshape(2, h, w) - a[0] * dy * dy - b[0] * dy - a[1] * dx * dx - b[1] * dx
        fin = np.isfinite(exp)
        np.testing.assert_allclose(at[fin], exp[fin], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("method", ["auto", "envelope"])
def test_binary_mask_equals_scipy_edt_squared(seed, method):
    rng = np.random.default_rng(20 + seed)
    h, w = int(rng.integers(5, 40)), int(rng.integers(5, 40))
    inside = rng.random((h, w)) < rng.uniform(0.005, 0.3)
    inside[rng.integers(h), rng.integers(w)] = True
    f = np.where(inside, 0.0, -np.inf).astype(np.float32)
    d = distance_transform_2d(f, (1.0, 1.0), (0.0, 0.0), method=method)
    exp = np.round(ndi.distance_transform_edt(~inside) ** 2)
    np.testing.assert_array_equal(-np.asarray(d), exp)


def test_constant_and_empty_maps():
    f = np.full((3, 4), 1.5, np.float32)
    np.testing.assert_array_equal(np.asarray(distance_transform_2d(f, 1.0, 0.0)), f)
    g = np.full((3, 4), -np.inf, np.float32)
    val, (iy, ix) = distance_transform_2d(g, 1.0, 0.0, return_argmax=True)
    assert np.all(np.isneginf(np.asarray(val)))
    assert not np.isnan(np.asarray(val)).any()


def test_vmap_jit_and_traced_coefficients():
    rng = np.random.default_rng(5)
    f = random_lines(rng, (3, 6, 7))
    fn = jax.jit(jax.vmap(lambda m, a: distance_transform_2d(m, (a, 2.0 * a), (0.5, -0.5))))
    a = jnp.asarray([0.5, 1.0, 2.0], jnp.float32)
    got = fn(f, a)
    for i in range(3):
        exp = brute_2d(f[i], (float(a[i]), 2.0 * float(a[i])), (0.5, -0.5))
        assert_close_with_inf(got[i], exp)


def test_no_retrace_for_same_shapes():
    rng = np.random.default_rng(6)
    distance_transform_2d(random_lines(rng, (5, 6)), (1.0, 2.0), (0.0, 0.0))
    before = ops.trace_counts()
    for k in range(3):
        distance_transform_2d(random_lines(rng, (5, 6)), (1.0 + k, 2.0), (0.1 * k, 0.0))
    assert ops.trace_counts() == before


def test_bad_input():
    f = np.zeros((4, 5), np.float32)
    with pytest.raises(ValueError, match="a must be > 0"):
        distance_transform_1d(f, 0.0, 0.0)
    with pytest.raises(ValueError, match="a must be > 0"):
        distance_transform_2d(f, (1.0, -1.0), 0.0)
    with pytest.raises(ValueError, match="b must be finite"):
        distance_transform_2d(f, 1.0, (float("nan"), 0.0))
    with pytest.raises(ValueError, match="a must be finite"):
        distance_transform_1d(f, float("nan"), 0.0)
    with pytest.raises(ValueError, match="method must be one of"):
        distance_transform_1d(f, 1.0, 0.0, method="fast")
    with pytest.raises(ValueError, match="at least 2 dims"):
        distance_transform_2d(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="floating"):
        distance_transform_1d(np.zeros(5, np.int32), 1.0, 0.0)
    with pytest.raises(ValueError, match="pair"):
        distance_transform_2d(f, (1.0, 2.0, 3.0))
