"""Oracle tests of the cube-lattice tree min-sum (ops.lattice)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import finite_abs_max, sum_atol

from mvpose_jax import ops
from mvpose_jax.ops import lattice


def _random_problem(rng, parents, k, B, ties=False, inf_frac=0.0):
    n = len(parents)
    L, K3 = k**3, (2 * k - 1) ** 3
    if ties:
        u = rng.integers(0, 3, (n, L, B)).astype(np.float32)
        t = rng.integers(0, 3, (n, K3, B)).astype(np.float32)
    else:
        u = rng.normal(size=(n, L, B)).astype(np.float32)
        t = rng.normal(size=(n, K3, B)).astype(np.float32)
    if inf_frac:
        u[rng.random(u.shape) < inf_frac] = np.inf
    return u, t


def _brute(u, t, parents, k):
    """Per problem: the minimum and the energy of every labelling, by enumeration."""
    n, L, B = u.shape
    K = 2 * k - 1
    g = lattice._grid(k)
    out = []
    for b in range(B):
        best = np.inf
        energies = {}
        for combo in itertools.product(range(L), repeat=n):
            e = sum(float(u[m, combo[m], b]) for m in range(n))
            for c, p in enumerate(parents):
                if p >= 0:
                    d = g[combo[p]] - g[combo[c]] + (k - 1)
                    e += float(t[c, (d[0] * K + d[1]) * K + d[2], b])
            energies[combo] = e
            best = min(best, e)
        out.append((best, energies))
    return out


def _energy_atol(u, t, parents, b, evaluations=1) -> float:
    """float32 bound of a minimum energy: n unary + (n - 1) pairwise terms, each at most the
    largest finite |entry| of its table (tests/tolerances.py)."""
    n = len(parents)
    terms = finite_abs_max(u[:, :, b], 1).sum()
    terms += sum(finite_abs_max(t[c, :, b]) for c, p in enumerate(parents) if p >= 0)
    return float(sum_atol(2 * n - 1, terms, evaluations=evaluations))


def _energy(u, t, parents, k, labels, b):
    K = 2 * k - 1
    g = lattice._grid(k)
    e = sum(float(u[m, labels[m], b]) for m in range(len(parents)))
    for c, p in enumerate(parents):
        if p >= 0:
            d = g[labels[p]] - g[labels[c]] + (k - 1)
            e += float(t[c, (d[0] * K + d[1]) * K + d[2], b])
    return e


@pytest.mark.parametrize(
    "parents,k",
    [((-1, 0, 1), 2), ((1, -1, 1, -1), 2), ((-1, 0, 0), 2), ((2, -1, -1), 2), ((-1, 0), 3)],
)
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("ties", [False, True])
def test_matches_bruteforce(parents, k, seed, ties):
    rng = np.random.default_rng(seed)
    B = 3
    u, t = _random_problem(rng, parents, k, B, ties=ties, inf_frac=0.1 if seed == 3 else 0.0)
    emin, labels = jax.jit(lattice.lattice_tree_min_sum, static_argnums=(2, 3))(u, t, parents, k)
    emin, labels = np.asarray(emin), np.asarray(labels)
    for b, (best, energies) in enumerate(_brute(u, t, parents, k)):
        if np.isinf(best):
            assert np.isinf(emin[b])
            continue
        np.testing.assert_allclose(emin[b], best, rtol=0, atol=_energy_atol(u, t, parents, b))
        # The returned labelling attains the minimum.
        # (its exact energy is within the float32 error of the minimum on either side)
        tol2 = _energy_atol(u, t, parents, b, evaluations=2)
        np.testing.assert_allclose(energies[tuple(labels[:, b])], best, rtol=0, atol=tol2)


@pytest.mark.parametrize("seed", range(3))
def test_matches_dense_tree_min_sum(seed):
    """Same minimum and labels as ops.tree_min_sum on the expanded dense tables (k = 3)."""
    rng = np.random.default_rng(seed)
    parents = (1, -1, 1, 2, 2, 0)
    k, B = 3, 4
    u, t = _random_problem(rng, parents, k, B)
    emin, labels = lattice.lattice_tree_min_sum(u, t, parents, k)
    dense = np.asarray(lattice.lattice_dense_tables(t, k))  # (N, B, L, L)
    for b in range(B):
        e_ref, s_ref = ops.tree_min_sum(u[:, :, b], dense[:, b], parents)
        tol2 = _energy_atol(u, t, parents, b, evaluations=2)  # two float32 evaluations
        np.testing.assert_allclose(float(emin[b]), float(e_ref), rtol=0, atol=tol2)
        np.testing.assert_allclose(
            _energy(u, t, parents, k, np.asarray(labels[:, b]), b),
            float(e_ref),
            rtol=0,
            atol=_energy_atol(u, t, parents, b, evaluations=3),  # labels' + e_ref's rounding
        )


def test_min_convolution_definition():
    rng = np.random.default_rng(0)
    k, B = 3, 5
    K = 2 * k - 1
    cost = rng.normal(size=(k**3, B)).astype(np.float32)
    table = rng.normal(size=(K**3, B)).astype(np.float32)
    out = np.asarray(lattice.lattice_min_convolution(table, cost, k))
    g = lattice._grid(k)
    ref = np.full((k**3, B), np.inf, np.float32)
    for a in range(k**3):
        for b in range(k**3):
            d = g[a] - g[b] + (k - 1)
            ref[a] = np.minimum(ref[a], cost[b] + table[(d[0] * K + d[1]) * K + d[2]])
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-6)


def test_batch_of_one_and_no_retrace():
    rng = np.random.default_rng(5)
    parents = (-1, 0, 1)
    k = 2
    u, t = _random_problem(rng, parents, k, 1)
    fn = jax.jit(lambda u, t: lattice.lattice_tree_min_sum(u, t, parents, k))
    emin, labels = fn(u, t)
    best, energies = _brute(u, t, parents, k)[0]
    np.testing.assert_allclose(float(emin[0]), best, rtol=0, atol=_energy_atol(u, t, parents, 0))
    tol2 = _energy_atol(u, t, parents, 0, evaluations=2)
    np.testing.assert_allclose(energies[tuple(np.asarray(labels[:, 0]))], best, rtol=0, atol=tol2)
    before = ops.trace_counts().get("lattice_tree_min_sum", 0)
    fn(u + 1.0, t)
    assert ops.trace_counts().get("lattice_tree_min_sum", 0) == before


def test_bad_input():
    u = jnp.zeros((3, 8, 2))
    t = jnp.zeros((3, 27, 2))
    with pytest.raises(ValueError, match="cycle"):
        lattice.lattice_tree_min_sum(u, t, (1, 2, 0), 2)
    with pytest.raises(ValueError, match="parents"):
        lattice.lattice_tree_min_sum(u, t, (-1, 5, 0), 2)
    with pytest.raises(ValueError, match="unaries"):
        lattice.lattice_tree_min_sum(u, t, (-1, 0, 0), 3)
    with pytest.raises(ValueError, match="pair_tables"):
        lattice.lattice_tree_min_sum(u, t[:, :8], (-1, 0, 0), 2)
    with pytest.raises(ValueError, match="k must be"):
        lattice.lattice_tree_min_sum(u, t, (-1, 0, 0), 0)
