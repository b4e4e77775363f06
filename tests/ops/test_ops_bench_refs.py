"""The NumPy peers of benchmarks/bench_ops.py solve the same problems as the kernels."""

import numpy as np
import pytest

from benchmarks import bench_ops
from mvpose_jax import ops


@pytest.mark.parametrize("seed", range(3))
def test_numpy_distance_transforms_match_ops(seed):
    rng = np.random.default_rng(seed)
    f = (rng.standard_normal((4, 13)) * 3).astype(np.float32)
    f[rng.random(f.shape) < 0.3] = -np.inf
    f[0] = -np.inf
    a, b = float(rng.uniform(0.2, 2.0)), float(rng.uniform(-1.0, 1.0))
    expected = np.asarray(ops.distance_transform_1d(f, a, b, method="dense"))
    dense = bench_ops.numpy_dt_dense_lines(f, a, b)
    env = np.stack([bench_ops.numpy_dt_envelope_line(line, a, b) for line in f])
    fin = np.isfinite(expected)
    for got in (dense, env):
        np.testing.assert_array_equal(np.isneginf(got), np.isneginf(expected))
        np.testing.assert_allclose(got[fin], expected[fin], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("seed", range(3))
def test_numpy_tree_reference_matches_ops(seed):
    rng = np.random.default_rng(seed)
    parents = np.array([1, -1, 1, 1, 2, 3, 2, 3, 6, 7])
    p, n, s = 3, 10, 5
    unaries = rng.standard_normal((p, n, s)).astype(np.float32)
    tables = [
        None if parents[c] < 0 else rng.standard_normal((p, s, s)).astype(np.float32)
        for c in range(n)
    ]
    scores, states = bench_ops.numpy_tree_solve(unaries, tables, parents, chunk=2)
    for i in range(p):
        res = ops.tree_max_product(
            unaries[i], [None if t is None else t[i] for t in tables], parents
        )
        np.testing.assert_allclose(scores[i], np.asarray(res.root_scores), rtol=1e-5, atol=1e-5)
    best = bench_ops.config_scores(unaries, tables, parents, states)
    np.testing.assert_allclose(best, scores.max(-1), rtol=1e-5, atol=1e-4)
