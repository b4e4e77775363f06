"""Tree max-product / min-sum against brute-force enumeration of small trees."""

import functools
import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import finite_abs_max, sum_atol

from mvpose_jax import ops
from mvpose_jax.ops import (
    configuration_score,
    tree_backtrack,
    tree_max_product,
    tree_max_product_fn,
    tree_min_sum,
    tree_structure,
)


def random_parents(rng, n):
    """A random tree over n nodes with a random root and a random node order."""
    perm = rng.permutation(n)
    parents = np.full(n, -1, np.int64)
    for k in range(1, n):
        parents[perm[k]] = perm[rng.integers(0, k)]
    return parents


def random_problem(rng, n, s, *, ties=False, neg_inf=True, masked=True):
    if ties:
        u = rng.integers(-2, 3, size=(n, s)).astype(np.float32)
        pw = rng.integers(-2, 3, size=(n, s, s)).astype(np.float32)
    else:
        u = rng.standard_normal((n, s)).astype(np.float32)
        pw = rng.standard_normal((n, s, s)).astype(np.float32)
    if neg_inf:
        u[rng.random((n, s)) < 0.15] = -np.inf
        pw[rng.random((n, s, s)) < 0.15] = -np.inf
    mask = None
    if masked:
        mask = rng.random((n, s)) > 0.2
    return u, pw, mask


def brute_force(u, pw, parents, mask):
    n, s = u.shape
    root = int(np.flatnonzero(parents == -1)[0])
    um = u if mask is None else np.where(mask, u, -np.inf)
    best = np.full(s, -np.inf)
    for cfg in itertools.product(range(s), repeat=n):
        total = sum(float(um[i, cfg[i]]) for i in range(n))
        for c in range(n):
            if parents[c] >= 0:
                total += float(pw[c, cfg[parents[c]], cfg[c]])
        best[cfg[root]] = max(best[cfg[root]], total)
    return best


def _abs_terms(u, pw) -> float:
    """Bound on the sum of |terms| of any configuration's score (tests/tolerances.py)."""
    return float(finite_abs_max(u, 1).sum() + finite_abs_max(pw, (1, 2)).sum())


def score_np(u, pw, parents, mask, states):
    um = u if mask is None else np.where(mask, u, -np.inf)
    total = sum(float(um[i, states[i]]) for i in range(len(states)))
    for c in range(len(states)):
        if parents[c] >= 0:
            total += float(pw[c, states[parents[c]], states[c]])
    return total


@pytest.mark.parametrize("seed", range(12))
def test_max_product_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 6))
    s = int(rng.integers(2, 5)) if n < 5 else int(rng.integers(2, 4))
    parents = random_parents(rng, n)
    masked = seed % 2 == 0
    probs = [random_problem(rng, n, s, ties=(seed + i) % 3 == 0, masked=masked) for i in range(3)]
    u = np.stack([q[0] for q in probs])
    pw = np.stack([q[1] for q in probs])
    mask = np.stack([q[2] for q in probs]) if masked else None
    solve = jax.vmap(
        lambda uu, pp, mm: tree_max_product(uu, pp, parents, state_mask=mm),
        (0, 0, 0 if masked else None),
    )
    batched = solve(u, pw, mask)
    decode = jax.vmap(jax.vmap(tree_backtrack, (None, 0)), (0, None))
    all_states = np.asarray(decode(batched, jnp.arange(s)))
    for i in range(3):
        mi = None if mask is None else mask[i]
        expected = brute_force(u[i], pw[i], parents, mi)
        # float32 max of sums of n unary + (n - 1) pairwise terms vs the exact enumeration
        tol = sum_atol(2 * n - 1, _abs_terms(u[i], pw[i]), evaluations=1)
        np.testing.assert_allclose(np.asarray(batched.root_scores[i]), expected, rtol=0, atol=tol)
        for r in range(s):
            states = all_states[i, r]
            assert states[batched.root] == r
            got = score_np(u[i], pw[i], parents, mi, states)
            if np.isfinite(expected[r]):
                # the decoded states' exact score: optimal up to the float32 error, both ways
                np.testing.assert_allclose(got, expected[r], rtol=0, atol=2 * tol)
                if mi is not None:
                    assert mi[np.arange(n), states].all()
            else:
                assert got == -np.inf
    # The per-edge sequence layout gives the same result.
    seq = [None if parents[c] < 0 else pw[0, c] for c in range(n)]
    single = tree_max_product(u[0], seq, parents, state_mask=None if mask is None else mask[0])
    np.testing.assert_array_equal(
        np.asarray(single.root_scores), np.asarray(batched.root_scores[0])
    )
    np.testing.assert_array_equal(np.asarray(tree_backtrack(single, 0)), all_states[0, 0])


@pytest.mark.parametrize("seed", range(4))
def test_argmax_table_consistent_with_backtrack(seed):
    rng = np.random.default_rng(100 + seed)
    n, s = 5, 3
    parents = random_parents(rng, n)
    u, pw, mask = random_problem(rng, n, s, ties=True)
    result = tree_max_product(u, pw, parents, state_mask=mask)
    table = np.asarray(result.argmax)
    assert table.shape == (n, s) and table.dtype == np.int32
    st = tree_structure(parents)
    for r in range(s):
        states = np.asarray(tree_backtrack(result, r))
        for c in st.order[1:]:
            assert states[c] == table[c, states[parents[c]]]


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("block_size", [None, 1, 3])
def test_fn_variant_equals_table_variant(seed, block_size):
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(3, 6))
    s = int(rng.integers(2, 6))
    parents = random_parents(rng, n)
    u, pw, mask = random_problem(rng, n, s, ties=seed % 2 == 0)
    table = jnp.asarray(pw)

    def pairwise_fn(c, sp_idx, sc_idx):
        return table[c][sp_idx][:, sc_idx]

    ref = tree_max_product(u, pw, parents, state_mask=mask)
    got = tree_max_product_fn(u, pairwise_fn, parents, block_size=block_size, state_mask=mask)
    np.testing.assert_array_equal(np.asarray(got.root_scores), np.asarray(ref.root_scores))
    np.testing.assert_array_equal(np.asarray(got.argmax), np.asarray(ref.argmax))
    for r in range(s):
        np.testing.assert_array_equal(
            np.asarray(tree_backtrack(got, r)), np.asarray(tree_backtrack(ref, r))
        )


@pytest.mark.parametrize("seed", range(6))
def test_min_sum_matches_brute_force(seed):
    rng = np.random.default_rng(300 + seed)
    n = int(rng.integers(3, 6))
    s = int(rng.integers(2, 4))
    parents = random_parents(rng, n)
    e_u = rng.random((n, s)).astype(np.float32) * 5
    e_pw = rng.random((n, s, s)).astype(np.float32) * 5
    e_pw[rng.random((n, s, s)) < 0.1] = np.inf
    mask = rng.random((n, s)) > 0.2 if seed % 2 else None
    best = -brute_force(-e_u, -e_pw, parents, mask).max()
    energy, states = tree_min_sum(e_u, e_pw, parents, state_mask=mask)
    np.testing.assert_allclose(float(energy), best, rtol=1e-5)
    if np.isfinite(best):
        np.testing.assert_allclose(
            -score_np(-e_u, -e_pw, parents, mask, np.asarray(states)), best, rtol=1e-5
        )
        np.testing.assert_allclose(
            -float(configuration_score(-e_u, -e_pw, parents, states, state_mask=mask)),
            best,
            rtol=1e-5,
        )


def test_all_neg_inf_and_single_node():
    parents = np.array([-1, 0, 0])
    u = np.full((3, 2), -np.inf, np.float32)
    pw = np.zeros((3, 2, 2), np.float32)
    result = tree_max_product(u, pw, parents)
    assert np.all(np.asarray(result.root_scores) == -np.inf)
    states = tree_backtrack(result, 1)
    assert states.shape == (3,) and int(states[0]) == 1
    single = tree_max_product(
        np.array([[1.0, 3.0]], np.float32), np.zeros((1, 2, 2), np.float32), [-1]
    )
    np.testing.assert_array_equal(np.asarray(single.root_scores), [1.0, 3.0])
    np.testing.assert_array_equal(np.asarray(tree_backtrack(single, 1)), [1])


def test_vmap_over_problems_and_root_states():
    rng = np.random.default_rng(7)
    n, s, p = 4, 3, 5
    parents = random_parents(rng, n)
    probs = [random_problem(rng, n, s, masked=False) for _ in range(p)]
    u = np.stack([q[0] for q in probs])
    pw = np.stack([q[1] for q in probs])
    solve = jax.jit(jax.vmap(functools.partial(tree_max_product, parents=parents)))
    res = solve(u, pw)
    assert res.root_scores.shape == (p, s)
    decode_all = jax.vmap(jax.vmap(tree_backtrack, (None, 0)), (0, None))
    states = np.asarray(decode_all(res, jnp.arange(s)))
    assert states.shape == (p, s, n)
    for i in range(p):
        exp = brute_force(u[i], pw[i], parents, None)
        tol = sum_atol(2 * n - 1, _abs_terms(u[i], pw[i]), evaluations=1)
        np.testing.assert_allclose(np.asarray(res.root_scores[i]), exp, rtol=0, atol=tol)
        for r in range(s):
            if np.isfinite(exp[r]):
                np.testing.assert_allclose(
                    score_np(u[i], pw[i], parents, None, states[i, r]), exp[r], rtol=0, atol=2 * tol
                )


def test_no_retrace_for_same_shapes():
    rng = np.random.default_rng(3)
    parents = np.array([2, 2, -1, 1])
    before = ops.trace_counts()
    for _ in range(3):
        u, pw, mask = random_problem(rng, 4, 3)
        res = tree_max_product(u, pw, parents, state_mask=mask)
        tree_backtrack(res, 0)
    after = ops.trace_counts()
    assert after.get("tree_max_product", 0) - before.get("tree_max_product", 0) <= 1
    assert after.get("tree_backtrack", 0) - before.get("tree_backtrack", 0) <= 1

    @jax.jit
    @chex.assert_max_traces(n=1)
    def solve(u, pw):
        return tree_max_product(u, pw, parents).root_scores

    for _ in range(3):
        u, pw, _ = random_problem(rng, 4, 3, masked=False)
        solve(u, pw)


def test_bad_input():
    u = np.zeros((3, 2), np.float32)
    pw = np.zeros((3, 2, 2), np.float32)
    with pytest.raises(ValueError, match="exactly one root"):
        tree_max_product(u, pw, [-1, -1, 0])
    with pytest.raises(ValueError, match="not a tree"):
        tree_max_product(u, pw, [-1, 2, 1])
    with pytest.raises(ValueError, match="self-loop"):
        tree_max_product(u, pw, [-1, 1, 0])
    with pytest.raises(ValueError, match="entries"):
        tree_structure([-1, 0], num_nodes=3)
    with pytest.raises(ValueError, match=r"lie in \[-1"):
        tree_max_product(u, pw, [-1, 5, 0])
    with pytest.raises(ValueError, match="pairwise must have shape"):
        tree_max_product(u, np.zeros((3, 2, 3), np.float32), [-1, 0, 0])
    with pytest.raises(ValueError, match="unaries must have shape"):
        tree_max_product(np.zeros(3, np.float32), pw, [-1, 0, 0])
    with pytest.raises(ValueError, match="state_mask must have shape"):
        tree_max_product(u, pw, [-1, 0, 0], state_mask=np.ones((3, 3), bool))
    with pytest.raises(ValueError, match=r"pairwise\[1\] must have shape"):
        tree_max_product(u, [None, np.zeros((2, 3)), np.zeros((2, 2))], [-1, 0, 0])
    with pytest.raises(ValueError, match="block_size"):
        tree_max_product_fn(u, lambda c, a, b: jnp.zeros((a.shape[0], 2)), [-1, 0, 0], block_size=0)
    with pytest.raises(ValueError, match="must return shape"):
        tree_max_product_fn(u, lambda c, a, b: jnp.zeros((2, 5)), [-1, 0, 0])
    with pytest.raises(ValueError, match="traced"):
        jax.jit(lambda par: tree_max_product(u, pw, par).root_scores)(jnp.array([-1, 0, 0]))
    res = tree_max_product(u, pw, [-1, 0, 0])
    with pytest.raises(ValueError, match="scalar"):
        tree_backtrack(res, jnp.array([[0, 1]]))


@pytest.mark.parametrize("seed", range(3))
def test_gradient_of_max_is_map_indicator(seed):
    """Danskin: d max_y S(y) / d(unaries, pairwise) is the indicator of the (unique) argmax."""
    rng = np.random.default_rng(400 + seed)
    n, s = 4, 3
    parents = random_parents(rng, n)
    u, pw, _ = random_problem(rng, n, s, neg_inf=False, masked=False)
    seq = [None if parents[c] < 0 else jnp.asarray(pw[c]) for c in range(n)]

    def best(uu, tables):
        return jnp.max(tree_max_product(uu, tables, parents).root_scores)

    gu, gpw = jax.jit(jax.grad(best, argnums=(0, 1)))(jnp.asarray(u), seq)
    res = tree_max_product(u, pw, parents)
    states = np.asarray(tree_backtrack(res, jnp.argmax(res.root_scores)))
    expected_u = np.zeros((n, s))
    expected_u[np.arange(n), states] = 1.0
    np.testing.assert_allclose(np.asarray(gu), expected_u, atol=1e-6)
    for c in range(n):
        if parents[c] >= 0:
            expected = np.zeros((s, s))
            expected[states[parents[c]], states[c]] = 1.0
            np.testing.assert_allclose(np.asarray(gpw[c]), expected, atol=1e-6)


def upward_np(u, pw, parents, mask):
    """Sequential float32 upward pass: deepest level first, children in increasing order."""
    st = tree_structure(parents)
    bel = (u if mask is None else np.where(mask, u, -np.inf)).astype(np.float32)
    for level in reversed(st.levels):
        msgs = {c: np.max(pw[c] + bel[c][None, :], axis=-1) for c in level}
        for c in level:
            bel[parents[c]] = bel[parents[c]] + msgs[c]
    return bel


@pytest.mark.parametrize("seed", range(4))
def test_upward_beliefs_bitwise_equal_sequential_numpy(seed):
    # Larger, bushier trees than brute force allows (several children per parent on
    # several levels, random root and node order): every belief, not just the root's,
    # must equal the sequential pass bit for bit, batched and in both layouts.
    rng = np.random.default_rng(300 + seed)
    n = int(rng.integers(6, 11))
    s = int(rng.integers(1, 40))
    parents = random_parents(rng, n)
    masked = seed % 2 == 1
    probs = [random_problem(rng, n, s, ties=seed % 3 == 0, masked=masked) for _ in range(3)]
    u = np.stack([q[0] for q in probs])
    pw = np.stack([q[1] for q in probs])
    mask = np.stack([q[2] for q in probs]) if masked else None
    expected = np.stack(
        [upward_np(u[i], pw[i], parents, None if mask is None else mask[i]) for i in range(3)]
    )
    root = int(np.flatnonzero(parents == -1)[0])
    seq = [None if c == root else pw[:, c] for c in range(n)]

    @jax.jit
    def solve(uu, pp, mm):
        return jax.vmap(
            lambda a, b, m: tree_max_product(a, b, parents, state_mask=m),
            (0, 0, 0 if masked else None),
        )(uu, pp, mm)

    for layout in (pw, seq):
        res = solve(u, layout, mask)
        np.testing.assert_array_equal(np.asarray(res.beliefs), expected)
        np.testing.assert_array_equal(np.asarray(res.root_scores), expected[:, root])


@pytest.mark.parametrize("size", [1, 2, 7, 72, 128, 129, 300])
def test_first_argmax_equals_numpy_argmax(size):
    """The backtracking's argmax (written out for short rows, two reductions for long
    ones) equals NumPy's: the lowest index of the maximum, 0 for a row of -inf; and the
    argmin likewise."""
    from mvpose_jax.ops._argmax import first_argmax, first_argmin

    rng = np.random.default_rng(size)
    x = rng.integers(0, 5, size=(size, 6, 4)).astype(np.float32)  # many ties
    x[:, 0, 0] = -np.inf
    x[: size // 2, 1, 1] = -np.inf
    x[:, 2, 2] = rng.normal(size=size).astype(np.float32)
    got = np.asarray(jax.jit(first_argmax)(jnp.asarray(x)))
    np.testing.assert_array_equal(got, np.argmax(x, axis=0))
    # The lattice kernel's argmin, on the middle axis: a row of +inf gives 0.
    y = np.moveaxis(-x, 0, 1)
    got = np.asarray(jax.jit(first_argmin, static_argnums=1)(jnp.asarray(y), 1))
    np.testing.assert_array_equal(got, np.argmin(y, axis=1))


@pytest.mark.parametrize("seed", range(3))
def test_backtrack_many_roots_equals_vmap(seed):
    rng = np.random.default_rng(seed)
    n, s = 7, 5
    parents = random_parents(rng, n)
    un = rng.integers(0, 3, size=(n, s)).astype(np.float32)  # ties
    pw = rng.integers(0, 3, size=(n, s, s)).astype(np.float32)
    for layout in (jnp.asarray(pw), tuple(jnp.asarray(t) for t in pw)):
        result = tree_max_product(un, layout, parents)
        roots = jnp.asarray([0, 3, 3, s - 1], jnp.int32)
        many = np.asarray(tree_backtrack(result, roots))
        one_by_one = np.stack([np.asarray(tree_backtrack(result, r)) for r in roots])
        np.testing.assert_array_equal(many, one_by_one)
        vm = np.asarray(jax.vmap(tree_backtrack, (None, 0))(result, roots))
        np.testing.assert_array_equal(many, vm)
    with pytest.raises(ValueError, match="scalar or"):
        tree_backtrack(result, jnp.zeros((2, 2), jnp.int32))


@pytest.mark.parametrize("batched", [False, True])
def test_argmax_table_equals_numpy(batched):
    """``TreeMaxProduct.argmax`` equals np.argmax over the child states of table + belief,
    for a single problem and under jax.vmap (ties and -inf included)."""
    rng = np.random.default_rng(7)
    n, s, b = 6, 9, 3
    parents = random_parents(rng, n)
    u = rng.integers(0, 3, size=(b, n, s)).astype(np.float32)
    u[:, 1, : s // 2] = -np.inf
    pw = rng.integers(0, 3, size=(b, n, s, s)).astype(np.float32)
    solve = lambda uu, pp: tree_max_product(uu, tuple(pp[c] for c in range(n)), parents)
    if batched:
        res = jax.vmap(solve)(jnp.asarray(u), jnp.asarray(pw))
        got = np.asarray(jax.jit(lambda r: r.argmax)(res))
    else:
        got = np.stack([np.asarray(solve(u[i], pw[i]).argmax) for i in range(b)])
    for i in range(b):
        beliefs = np.asarray(solve(u[i], pw[i]).beliefs)
        for c in range(n):
            want = 0 if parents[c] < 0 else np.argmax(pw[i, c] + beliefs[c][None, :], axis=-1)
            np.testing.assert_array_equal(got[i, c], want)
