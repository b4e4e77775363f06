"""ops.greedy_suppression against the sequential greedy loop, batched, and its errors."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax import ops


def _sequential(ok, conflict):
    keep = np.zeros_like(ok)
    for i in range(len(ok)):
        keep[i] = ok[i] and not any(keep[j] and conflict[i, j] for j in range(i))
    return keep


def test_greedy_suppression_equals_the_sequential_loop_batched():
    rng = np.random.default_rng(0)
    ok = rng.random((4, 3, 40)) < 0.8
    conflict = rng.random((4, 3, 40, 40)) < 0.15  # asymmetric: only j < i is read
    got = np.asarray(ops.greedy_suppression(jnp.asarray(ok), jnp.asarray(conflict)))
    for idx in np.ndindex(4, 3):
        np.testing.assert_array_equal(got[idx], _sequential(ok[idx], conflict[idx]))


def test_greedy_suppression_a_chain_alternates():
    """Each item conflicts with the one before: kept, dropped, kept, ... (the longest
    chain of dependent steps)."""
    r = 9
    conflict = np.eye(r, k=-1, dtype=bool)
    got = np.asarray(ops.greedy_suppression(jnp.ones(r, bool), jnp.asarray(conflict)))
    np.testing.assert_array_equal(got, np.arange(r) % 2 == 0)


def test_greedy_suppression_checks_shapes():
    with pytest.raises(ValueError, match=r"conflict must end in \(3, 3\)"):
        ops.greedy_suppression(jnp.ones(3, bool), jnp.ones((3, 4), bool))
