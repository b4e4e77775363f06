"""The hybrid distance transform (sparse gather, certified windows, exact fallback).

Each case is built so that a known branch runs (checked with the branch conditions
themselves) and compared against the O(n^2) definition, scipy's EDT on binary masks, and
the value at the returned argmax. Shapes are shared across seeds so each jitted kernel
compiles once.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
from test_ops_dt import assert_close_with_inf
from tolerances import assert_within, sum_atol

from mvpose_jax import ops
from mvpose_jax.ops import distance_transform_1d, distance_transform_2d, dt

LINES, N = 6, 160


def brute_1d(f, a, b):
    n = f.shape[-1]
    d = (np.arange(n)[:, None] - np.arange(n)[None, :]).astype(np.float64)
    with np.errstate(invalid="ignore"):
        return (f[..., None, :].astype(np.float64) - a * d * d - b * d).max(-1)


def brute_2d(f, a, b):
    h, w = f.shape[-2:]
    yy, xx = np.mgrid[0:h, 0:w]
    flat = f.astype(np.float64).reshape(*f.shape[:-2], -1)
    out = np.full(f.shape, -np.inf)
    for y in range(h):
        for x in range(w):
            dy, dx = (y - yy).astype(np.float64), (x - xx).astype(np.float64)
            cost = a[0] * dy * dy + b[0] * dy + a[1] * dx * dx + b[1] * dx
            out[..., y, x] = (flat - cost.reshape(-1)).max(-1)
    return out


def branch_of(f, a, b):
    """Which hybrid branch runs for lines f (L, n) along the last axis."""
    most = int(np.max(np.sum(f > -np.inf, axis=-1)))
    for k in dt._SPARSE_SIZES:
        if most <= k:
            return f"sparse{k}"
    for half in dt.HYBRID_WINDOWS:
        if bool(_window_passes(jnp.asarray(f), jnp.float32(a), jnp.float32(b), half)):
            return f"window{half}"
    return "fallback"


@functools.partial(jax.jit, static_argnums=3)
def _window_passes(f, a, b, half):
    best, _ = dt._window_lines(f, a, b, 1, half)
    return dt._window_certified(f, best, a, b, 1, half)


def make_case(kind, rng):
    """Lines (LINES, N) and coefficients that exercise one hybrid branch."""
    if kind.startswith("sparse"):
        k = int(kind.removeprefix("sparse"))
        sizes = (0,) + dt._SPARSE_SIZES
        f = np.full((LINES, N), -np.inf, np.float32)
        for line in f:
            m = int(rng.integers(sizes[sizes.index(k) - 1] + 1, k + 1))
            line[rng.choice(N, m, replace=False)] = rng.standard_normal(m) * 5
        f[0] = -np.inf  # an all -inf line
        a, b = float(rng.uniform(0.01, 2.0)), float(rng.uniform(-3.0, 3.0))
    elif kind == "window24":
        f = (rng.random((LINES, N)) * 4).astype(np.float32)
        f[rng.random(f.shape) < 0.2] = -np.inf
        a, b = float(rng.uniform(0.5, 2.0)), float(rng.uniform(-2.0, 2.0))
    elif kind == "window64":
        # Peaks every 60 positions own their neighbours up to 30 away: beyond the first
        # window, inside the second.
        f = rng.random((LINES, N)).astype(np.float32)
        f[rng.random(f.shape) < 0.1] = -np.inf
        start = rng.integers(0, 30, LINES)
        for line, s0 in zip(f, start):
            line[s0::60] = 20.0
        a, b = 0.01, float(rng.uniform(-0.05, 0.05))
    else:  # fallback: one far peak owns the whole line
        f = rng.random((LINES, N)).astype(np.float32)
        f[rng.random(f.shape) < 0.3] = -np.inf
        f[:, rng.integers(0, 10)] = 100.0
        a, b = 0.002, float(rng.uniform(-0.2, 0.2))
    return f, a, b


def check_argmax(f, val, arg, a, b, exp):
    arg = np.asarray(arg)
    assert arg.dtype == np.int32 and arg.shape == f.shape
    assert arg.min() >= 0 and arg.max() < f.shape[-1]
    d = (np.arange(f.shape[-1]) - arg).astype(np.float64)
    at = np.take_along_axis(f.astype(np.float64), arg, -1) - a * d * d - b * d
    fin = np.isfinite(exp)
    np.testing.assert_allclose(at[fin], exp[fin], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(val)[fin], at[fin], rtol=1e-5, atol=1e-5)
    assert np.all(arg[~np.isfinite(exp)] == 0)


@pytest.mark.parametrize(
    "kind", ["sparse8", "sparse24", "sparse64", "window24", "window64", "fallback"]
)
@pytest.mark.parametrize("seed", range(3))
def test_1d_each_branch_matches_definition(kind, seed):
    rng = np.random.default_rng(100 + seed)
    f, a, b = make_case(kind, rng)
    assert branch_of(f, a, b) == kind
    exp = brute_1d(f, a, b)
    val = distance_transform_1d(f, a, b, method="hybrid")
    assert_close_with_inf(val, exp)
    val, arg = distance_transform_1d(f, a, b, method="hybrid", return_argmax=True)
    assert_close_with_inf(val, exp)
    check_argmax(f, val, arg, a, b, exp)


@pytest.mark.parametrize("seed", range(3))
def test_1d_integer_ties_and_constant_lines_exact(seed):
    rng = np.random.default_rng(200 + seed)
    f = rng.integers(-3, 3, (LINES, N)).astype(np.float32)
    f[rng.random(f.shape) < 0.5] = -np.inf
    f[1] = 2.0  # constant line
    f[2] = -np.inf
    f[3] = -np.inf
    f[3, [10, 10 + 2 * 25]] = 0.0  # two sources exactly W + 1 from the midpoint
    for a, b in ((1.0, 0.0), (1.0, 1.0), (2.0, -4.0)):
        exp = brute_1d(f, a, b)
        val, arg = distance_transform_1d(f, a, b, method="hybrid", return_argmax=True)
        np.testing.assert_array_equal(np.asarray(val), exp.astype(np.float32))
        check_argmax(f, val, arg, a, b, exp)
        np.testing.assert_array_equal(np.asarray(distance_transform_1d(f, a, b)), np.asarray(val))


def test_window_certificate_margin_rejects_exact_ties_outside():
    # At p the only source inside the window scores exactly what the sources just outside
    # it score (-(W + 1)^2): the strict margin must refuse; one unit better it accepts.
    half, p = dt.HYBRID_WINDOWS[0], 80
    f = np.zeros((LINES, N), np.float32)
    f[:, p - half + 1 : p + half + 1] = -np.inf
    f[:, p - half] = half**2 - (half + 1) ** 2
    args = (jnp.float32(1.0), jnp.float32(0.0), half)
    assert not bool(_window_passes(jnp.asarray(f), *args))
    f[:, p - half] += 1.0
    assert bool(_window_passes(jnp.asarray(f), *args))
    exp = brute_1d(f, 1.0, 0.0)
    np.testing.assert_array_equal(np.asarray(distance_transform_1d(f, 1.0, 0.0)), exp)


@pytest.mark.parametrize("seed", range(3))
def test_2d_hybrid_matches_definition_with_argmax(seed):
    rng = np.random.default_rng(300 + seed)
    h, w = 48, 52
    f = (rng.standard_normal((2, h, w)) * 3).astype(np.float32)
    f[rng.random(f.shape) < [0.3, 0.97][seed % 2]] = -np.inf
    a = (float(rng.uniform(0.05, 2)), float(rng.uniform(0.05, 2)))
    b = (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)))
    exp = brute_2d(f, a, b)
    assert_close_with_inf(distance_transform_2d(f, a, b), exp)
    val, (iy, ix) = distance_transform_2d(f, a, b, return_argmax=True)
    assert_close_with_inf(val, exp)
    iy, ix = np.asarray(iy), np.asarray(ix)
    yy, xx = np.mgrid[0:h, 0:w]
    dy, dx = (yy - iy).astype(np.float64), (xx - ix).astype(np.float64)
    src = np.take_along_axis(f.reshape(2, -1), (iy * w + ix).reshape(2, -1), -1).reshape(f.shape)
    at = src - a[0] * dy * dy - b[0] * dy - a[1] * dx * dx - b[1] * dx
    fin = np.isfinite(exp)
    np.testing.assert_allclose(at[fin], exp[fin], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("density", [0.001, 0.01, 0.05, 0.3])
@pytest.mark.parametrize("seed", range(2))
def test_binary_mask_equals_scipy_edt_squared_and_indices(density, seed):
    rng = np.random.default_rng(400 + seed)
    h, w = 48, 52
    inside = rng.random((2, h, w)) < density
    inside[:, rng.integers(h), rng.integers(w)] = True
    f = np.where(inside, 0.0, -np.inf).astype(np.float32)
    exp = np.stack([np.round(ndi.distance_transform_edt(~m) ** 2) for m in inside])
    np.testing.assert_array_equal(-np.asarray(distance_transform_2d(f)), exp)
    val, (iy, ix) = distance_transform_2d(f, return_argmax=True)
    np.testing.assert_array_equal(-np.asarray(val), exp)
    yy, xx = np.mgrid[0:h, 0:w]
    iy, ix = np.asarray(iy), np.asarray(ix)
    assert np.all(np.take_along_axis(inside.reshape(2, -1), (iy * w + ix).reshape(2, -1), -1))
    np.testing.assert_array_equal((yy - iy) ** 2 + (xx - ix) ** 2, exp)


def test_hybrid_under_vmap_and_traced_coefficients():
    # Under vmap the run-time branches see a batched predicate and become selects.
    rng = np.random.default_rng(7)
    f, _, _ = make_case("window24", rng)
    f[0] = make_case("sparse8", rng)[0][1]  # one line would take the sparse branch alone
    a = jnp.asarray(rng.uniform(0.002, 2.0, LINES), jnp.float32)
    fn = jax.jit(jax.vmap(lambda line, a: distance_transform_1d(line, a, 0.3)))
    got = fn(f, a)
    for i in range(LINES):
        assert_close_with_inf(got[i], brute_1d(f[i], float(a[i]), 0.3))


def test_auto_picks_hybrid_from_min_length():
    n = dt.HYBRID_MIN_LENGTH
    assert dt._resolve_method("auto", n, False) == "hybrid"
    assert dt._resolve_method("auto", n, True) == "hybrid"
    assert dt._resolve_method("auto", n - 1, False) == "dense"
    assert dt._resolve_method("auto", n - 1, True) == "envelope"


def test_hybrid_does_not_retrace_for_same_shapes():
    rng = np.random.default_rng(8)
    distance_transform_1d(rng.standard_normal((LINES, N)).astype(np.float32), 1.0, 0.0)
    before = ops.trace_counts()
    for k in range(3):
        f = make_case(["sparse8", "window24", "fallback"][k], rng)[0]
        distance_transform_1d(f, 1.0 + k, 0.1 * k)
    assert ops.trace_counts() == before


def _mixed_batch(seed):
    """Four 60 x 80 maps that would each take another hybrid branch: dense, sparse, medium,
    empty."""
    rng = np.random.default_rng(seed)
    f = rng.random((4, 3, 60, 80)).astype(np.float32)
    f[1] = np.where(rng.random(f[1].shape) < 0.02, f[1], -np.inf)
    f[2] = np.where(rng.random(f[2].shape) < 0.3, f[2], -np.inf)
    f[3] = -np.inf
    return f


_dt_vmapped = jax.jit(jax.vmap(lambda f: distance_transform_2d(f, a=(0.01, 0.02), b=(0.1, -0.2))))


@pytest.mark.parametrize("seed", range(3))
def test_hybrid_under_vmap_matches_the_definition_and_keeps_its_branches(seed):
    f = _mixed_batch(seed)
    got = np.asarray(_dt_vmapped(f))
    for i in range(f.shape[0]):
        col = brute_1d(np.swapaxes(f[i], -1, -2), 0.01, 0.1)
        want = brute_1d(np.swapaxes(col, -1, -2), 0.02, -0.2)
        assert_close_with_inf(got[i], want)
    # The run-time branches survive vmap (they are not turned into selects of every branch).
    jaxpr = str(jax.make_jaxpr(jax.vmap(lambda g: distance_transform_2d(g, a=0.01)))(f))
    assert "cond" in jaxpr


def test_hybrid_vmap_with_per_example_coefficients():
    f = _mixed_batch(7)[:2]
    a = jnp.asarray([0.01, 0.05], jnp.float32)
    got = np.asarray(jax.vmap(lambda g, c: distance_transform_1d(g, c, 0.0))(f, a))
    for i in range(2):
        assert_close_with_inf(got[i], brute_1d(f[i], float(a[i]), 0.0))


@pytest.mark.parametrize("batched", [pytest.param(False, marks=pytest.mark.slow), True])
def test_hybrid_gradient_is_the_max_gradient(batched):
    """The hybrid's custom gradient equals autodiff through the dense method."""
    f = _mixed_batch(3)[:2] if batched else _mixed_batch(3)[0]
    w = jnp.asarray(np.random.default_rng(1).random(f.shape[-2:]), jnp.float32)

    def loss(g, a, b, method):
        d = distance_transform_2d(g, a=(a, 0.02), b=(b, 0.1), method=method)
        return jnp.sum(jnp.where(d > -jnp.inf, d, 0.0) * w)

    if batched:

        def loss_b(g, a, b, method):
            return jnp.sum(jax.vmap(lambda x: loss(x, a, b, method))(g))
    else:
        loss_b = loss
    grads = jax.grad(loss_b, argnums=(0, 1, 2))
    got = grads(jnp.asarray(f), 0.01, -0.3, "auto")
    want = grads(jnp.asarray(f), 0.01, -0.3, "dense")
    # Each gradient is a float32 sum over the image's pixels (two orders): for f, of the w
    # of the pixels whose maximum a source gives (all >= 0); for a, of -w * dy**2 (all one
    # sign); for b, of -w * dy, whose |terms| sum to at most that of a's (|dy| <= dy**2 for
    # integer offsets). So the sums of |terms| are |g_f|, |g_a| and |g_a|.
    n = f.size  # every pixel of every image (an upper bound on the terms of each sum)
    abs_sums = (np.abs(np.asarray(want[0])), np.abs(float(want[1])), np.abs(float(want[1])))
    for name, g1, g2, s in zip(("f", "a", "b"), got, want, abs_sums):
        assert_within(g1, g2, sum_atol(n, s, ops=2), f"gradient of {name}")
