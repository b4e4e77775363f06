"""Masked median filter vs scipy.ndimage.generic_filter; label cubes vs explicit loops."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi

from mvpose_jax import ops
from mvpose_jax.ops import cube_offsets, evaluate_labels, masked_median_filter


def lower_median_ignoring_zeros(window):
    vals = np.sort(window[window != 0])
    return 0.0 if vals.size == 0 else vals[(vals.size - 1) // 2]


def scipy_reference(depth, size):
    out = ndi.generic_filter(
        depth.astype(np.float64), lower_median_ignoring_zeros, size=size, mode="constant", cval=0.0
    )
    return out.astype(depth.dtype)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("size", [1, 3, 5, 7])
def test_median_matches_scipy_uint16(seed, size):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 13)), int(rng.integers(1, 13))
    depth = rng.integers(0, 8 if seed % 2 else 5000, (h, w)).astype(np.uint16)
    depth[rng.random((h, w)) < rng.uniform(0.0, 0.9)] = 0
    got = masked_median_filter(depth, size)
    assert got.dtype == jnp.uint16 and got.shape == depth.shape
    np.testing.assert_array_equal(np.asarray(got), scipy_reference(depth, size))


@pytest.mark.parametrize("seed", range(3))
def test_median_float_and_batched(seed):
    rng = np.random.default_rng(10 + seed)
    depth = rng.uniform(500, 4000, (2, 3, 9, 10)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.4] = 0
    got = np.asarray(masked_median_filter(depth, 5))
    for i, j in itertools.product(range(2), range(3)):
        np.testing.assert_array_equal(got[i, j], scipy_reference(depth[i, j], 5))


@pytest.mark.parametrize("seed", range(3))
def test_median_float32_signs_infinities_ties(seed):
    """float32 runs on integer keys of the floats: negatives, -0.0 (missing, like 0), +-inf,
    tiny values and ties sort as floats do (no subnormals: XLA:CPU flushes them to zero)."""
    rng = np.random.default_rng(20 + seed)
    pool = np.array(
        [-3.5, -1e-3, -0.0, 0.0, 1e-30, 2.0, 2.0, 7.25, np.inf, -np.inf, 1e30], np.float32
    )
    depth = rng.choice(pool, size=(9, 11)).astype(np.float32)
    depth[:4] = rng.uniform(-50, 50, (4, 11)).astype(np.float32)
    got = np.asarray(masked_median_filter(depth, 3))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, scipy_reference(depth, 3))
    assert not np.any(np.signbit(got) & (got == 0))  # windows without readings give +0


def test_median_edge_cases_and_traces():
    np.testing.assert_array_equal(np.asarray(masked_median_filter(np.zeros((6, 7), np.uint16))), 0)
    const = np.full((5, 5), 1234, np.uint16)
    np.testing.assert_array_equal(np.asarray(masked_median_filter(const)), const)
    rng = np.random.default_rng(0)
    masked_median_filter(rng.integers(0, 9, (8, 8)).astype(np.uint16), 3)
    before = ops.trace_counts()
    for _ in range(3):
        masked_median_filter(rng.integers(0, 9, (8, 8)).astype(np.uint16), 3)
    assert ops.trace_counts() == before


def test_median_bad_input():
    with pytest.raises(ValueError, match="odd int"):
        masked_median_filter(np.zeros((4, 4), np.uint16), 4)
    with pytest.raises(ValueError, match="odd int"):
        masked_median_filter(np.zeros((4, 4), np.uint16), 0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., H, W\)"):
        masked_median_filter(np.zeros(4, np.uint16))
    with pytest.raises(ValueError, match="NaN"):
        masked_median_filter(np.full((3, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="dtype"):
        masked_median_filter(np.zeros((3, 3), bool))


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("step", [1.0, 12.5])
def test_cube_offsets(k, step):
    off = np.asarray(cube_offsets(k, step))
    assert off.shape == (k**3, 3) and off.dtype == np.float32
    axis = [(i - (k - 1) / 2) * step for i in range(k)]
    expected = np.array(list(itertools.product(axis, axis, axis)), np.float32)
    np.testing.assert_array_equal(off, expected)
    np.testing.assert_allclose(off.mean(0), 0.0, atol=1e-6)
    if k % 2:
        np.testing.assert_array_equal(off[(k**3 - 1) // 2], 0.0)


def test_evaluate_labels_matches_loop_and_calls_once():
    rng = np.random.default_rng(3)
    centers = rng.uniform(-100, 100, (4, 3)).astype(np.float32)
    offsets = cube_offsets(3, 10.0)
    target = jnp.asarray(rng.uniform(-100, 100, (4, 3)).astype(np.float32))
    calls = []

    def fn(points):
        calls.append(points.shape)
        return -jnp.sum((points - target[:, None, :]) ** 2, axis=-1)

    got = np.asarray(evaluate_labels(fn, centers, offsets))
    assert calls == [(4, 27, 3)]
    for j in range(4):
        for l in range(27):
            p = centers[j] + np.asarray(offsets)[l]
            np.testing.assert_allclose(
                got[j, l], -np.sum((p - np.asarray(target[j])) ** 2), rtol=1e-5
            )
    per_joint = np.stack([np.asarray(offsets) * (j + 1) for j in range(4)])
    got2 = np.asarray(jax.jit(lambda c, o: evaluate_labels(fn, c, o))(centers, per_joint))
    np.testing.assert_allclose(
        got2[2], np.asarray(fn(jnp.asarray(centers[:, None] + per_joint)))[2], rtol=1e-6
    )


def test_label_cube_bad_input():
    with pytest.raises(ValueError, match="step must be finite and > 0"):
        cube_offsets(3, -1.0)
    with pytest.raises(ValueError, match="step must be finite and > 0"):
        cube_offsets(3, float("nan"))
    with pytest.raises(ValueError, match="k must be an int >= 1"):
        cube_offsets(0, 1.0)
    with pytest.raises(ValueError, match=r"centers must have shape \(J, 3\)"):
        evaluate_labels(lambda p: p[..., 0], np.zeros((4, 2)), cube_offsets(2, 1.0))
    with pytest.raises(ValueError, match="offsets must have shape"):
        evaluate_labels(lambda p: p[..., 0], np.zeros((4, 3)), np.zeros((3, 8, 3)))
    with pytest.raises(ValueError, match="fn must map points"):
        evaluate_labels(lambda p: p, np.zeros((4, 3)), cube_offsets(2, 1.0))
