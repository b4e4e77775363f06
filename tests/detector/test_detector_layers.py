"""The detector's convolution (space-to-depth stem, per-tap GEMM kernel gradients) and max
pooling against their ``lax`` definitions: values and both gradients, several seeds and
shapes, including odd sizes, strides, dilations and ties in the pooling windows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import assert_within, sum_atol

from mvpose_jax.detector import layers as L


def _lax(x, k, s, p, d):
    return jax.lax.conv_general_dilated(
        x,
        k,
        (s, s),
        ((p, p), (p, p)),
        rhs_dilation=(d, d),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )


# (H, W, C, O, k, stride, padding, dilation) covering every branch of conv2d:
CASES = [
    (17, 22, 4, 8, 7, 2, 3, 1),  # the RGB-D stem, space-to-depth, odd height
    (16, 21, 1, 5, 7, 2, 3, 1),  # depth stem, odd width
    (9, 9, 3, 4, 3, 2, 1, 1),  # small strided 3x3, space-to-depth
    (10, 13, 6, 4, 5, 3, 2, 1),  # stride 3 with k not a multiple of the stride
    (11, 14, 8, 16, 1, 2, 0, 1),  # strided 1x1 (downsample), GEMM gradient
    (7, 9, 16, 8, 1, 1, 0, 1),  # 1x1, GEMM gradient
    (12, 10, 8, 8, 3, 1, 1, 1),  # small 3x3, XLA's own gradient
    (9, 11, 96, 96, 3, 1, 2, 2),  # dilated 2, GEMM gradient (96 * 96 >= 8192)
    (10, 8, 96, 128, 3, 1, 4, 4),  # dilated 4, GEMM gradient
    (8, 9, 96, 96, 3, 2, 1, 1),  # strided 3x3 with many channels, GEMM gradient
    (6, 7, 8, 8, 3, 1, 2, 2),  # small dilated, XLA's gradient
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_conv2d_matches_lax_values_and_gradients(case, seed):
    h, w, c, o, k, s, p, d = case
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(2, h, w, c)), jnp.float32)
    kern = jnp.asarray(rng.normal(size=(k, k, c, o)) / np.sqrt(k * k * c), jnp.float32)
    want = _lax(x, kern, s, p, d)
    got = jax.jit(L.conv2d, static_argnums=(2, 3, 4))(x, kern, s, p, d)
    assert got.shape == want.shape
    g = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
    # float32 bounds (tests/tolerances.py): an output is a dot product of k*k*c terms, an input
    # gradient entry of at most k*k*o, a kernel gradient entry of B*ho*wo; the sums of the
    # terms' absolute values are the same convolution and vjp of |x|, |kern|, |g| (float64).
    with jax.enable_x64(True):
        ax, ak, ag = (np.abs(np.asarray(a, np.float64)) for a in (x, kern, g))
        abs_y = np.asarray(_lax(ax, ak, s, p, d))
        abs_gx, abs_gk = jax.vjp(lambda v, kk: _lax(v, kk, s, p, d), ax, ak)[1](ag)
    tol_y = sum_atol(k * k * c, abs_y)
    tol_gx = sum_atol(k * k * o, abs_gx)
    tol_gk = sum_atol(g.shape[0] * g.shape[1] * g.shape[2], abs_gk)
    assert_within(got, want, tol_y, "conv2d values")

    def grads(f):
        return jax.jit(lambda x, kern, g: jax.vjp(f, x, kern)[1](g))(x, kern, g)

    gx_w, gk_w = grads(lambda x, kern: _lax(x, kern, s, p, d))
    gx, gk = grads(lambda x, kern: L.conv2d(x, kern, s, p, d))
    assert_within(gx, gx_w, tol_gx, "conv2d input gradient")
    assert_within(gk, gk_w, tol_gk, "conv2d kernel gradient")


def test_conv2d_bad_input():
    x = jnp.zeros((1, 8, 8, 4))
    with pytest.raises(ValueError, match="kernel"):
        L.conv2d(x, jnp.zeros((3, 3, 3, 8)))
    with pytest.raises(ValueError, match="kernel"):
        L.conv2d(x[0], jnp.zeros((3, 3, 4, 8)))
    with pytest.raises(ValueError, match="stride"):
        L.conv2d(x, jnp.zeros((3, 3, 4, 8)), stride=0)


def _nnx_pool(x, k, s, p):
    from flax import nnx

    return nnx.max_pool(x, (k, k), strides=(s, s), padding=((p, p), (p, p)))


@pytest.mark.parametrize(
    "shape,k,s,p",
    [
        ((2, 13, 16, 3), 3, 2, 1),
        ((1, 12, 9, 5), 3, 2, 1),
        ((2, 8, 8, 2), 2, 2, 0),
        ((1, 10, 11, 2), 3, 1, 1),
    ],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ties", [False, True])
def test_max_pool_matches_nnx_values_and_gradient(shape, k, s, p, seed, ties):
    rng = np.random.default_rng(seed)
    # with ties: few distinct values (and ReLU-like zeros), so windows hold equal maxima
    x = rng.integers(0, 3, size=shape).astype(np.float32) if ties else rng.normal(size=shape)
    x = jnp.asarray(x, jnp.float32)
    want = _nnx_pool(x, k, s, p)
    got = jax.jit(L.max_pool, static_argnums=(1, 2, 3))(x, k, s, p)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    g = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
    gw = jax.jit(lambda x, g: jax.vjp(lambda v: _nnx_pool(v, k, s, p), x)[1](g)[0])(x, g)
    gg = jax.jit(lambda x, g: jax.vjp(lambda v: L.max_pool(v, k, s, p), x)[1](g)[0])(x, g)
    # an input's gradient sums the g of the <= ceil(k/s)**2 windows routed to it; the sum of
    # their |g| is the same routing of |g| (float64, same maxima: x is exact in float64)
    with jax.enable_x64(True):
        x64, ag = np.asarray(x, np.float64), np.abs(np.asarray(g, np.float64))
        abs_g = jax.vjp(lambda v: _nnx_pool(v, k, s, p), x64)[1](ag)[0]
    tol = sum_atol(((k + s - 1) // s) ** 2, abs_g)
    assert_within(gg, gw, tol, "max_pool gradient")
