"""Exact min-sum on trees of cube-labelled nodes whose pair costs depend on label differences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.ops._argmax import first_argmin
from mvpose_jax.ops._parents import parent_array
from mvpose_jax.ops._tracing import count_trace

__all__ = [
    "LatticeForest",
    "lattice_dense_tables",
    "lattice_forest",
    "lattice_min_convolution",
    "lattice_tree_min_sum",
]


@dataclasses.dataclass(frozen=True)
class LatticeForest:
    """Host-side structure of a forest given by a parent array (-1 marks a root).

    Attributes:
      parents: (N,) parent of every node, -1 for roots.
      roots: the root nodes.
      upward: groups of non-root nodes, each group's nodes of equal subtree height, in
        increasing height: every node's children are in earlier groups.
      downward: groups of non-root nodes of equal depth, in increasing depth.
    """

    parents: tuple[int, ...]
    roots: tuple[int, ...]
    upward: tuple[tuple[int, ...], ...]
    downward: tuple[tuple[int, ...], ...]


def lattice_forest(parents) -> LatticeForest:
    """Validates a parent array (a forest: -1 for roots, no cycles) and groups its nodes.

    Raises:
      ValueError: if ``parents`` is not a 1-D integer sequence describing a forest.
    """
    arr = parent_array(parents)
    n = arr.size
    par = tuple(int(p) for p in arr)
    depth = [-1] * n
    for c in range(n):
        path, node = [], c
        while node != -1 and depth[node] < 0:
            if node in path:
                raise ValueError(f"parents has a cycle through node {node}: {list(par)}")
            path.append(node)
            node = par[node]
        d = -1 if node == -1 else depth[node]
        for m in reversed(path):
            d += 1
            depth[m] = d
    height = [0] * n
    for c in sorted(range(n), key=lambda m: -depth[m]):
        if par[c] >= 0:
            height[par[c]] = max(height[par[c]], height[c] + 1)
    non_roots = [c for c in range(n) if par[c] >= 0]
    upward = tuple(
        tuple(c for c in non_roots if height[c] == h)
        for h in sorted({height[c] for c in non_roots})
    )
    downward = tuple(
        tuple(c for c in non_roots if depth[c] == d) for d in sorted({depth[c] for c in non_roots})
    )
    roots = tuple(c for c in range(n) if par[c] == -1)
    return LatticeForest(par, roots, upward, downward)


def _check_k(k) -> int:
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise ValueError(f"k must be an int >= 1, got {k!r}")
    return int(k)


def _grid(k: int) -> np.ndarray:
    """(k**3, 3) int32 cube coordinates of every label, C order."""
    g = np.stack(np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"), -1)
    return g.reshape(-1, 3).astype(np.int32)


def _minplus(table: jax.Array, cost: jax.Array, k: int) -> jax.Array:
    """(n, K, K, K, B) tables, (n, k, k, k, B) child costs → (n, k, k, k, B) messages.

    n independent correlations (no checks). One loop step per (bx, by) child row, the k
    labels bz of the row unrolled: one fused pass over the messages per row instead of one
    per label, and k * k loop steps instead of k**3, which is what a small batch pays for.
    The group axis leads, so the caller's (node, label, batch) arrays need no transpose.
    """
    n, B = cost.shape[0], cost.shape[-1]
    c = k - 1

    def body(i, out):
        bx, by = i // k, i % k
        for bz in range(k):
            win = jax.lax.dynamic_slice(table, (0, c - bx, c - by, c - bz, 0), (n, k, k, k, B))
            cand = win + cost[:, bx, by, bz, None, None, None]
            # A compare and select, not jnp.minimum: XLA:CPU lowers the select to one
            # vector min instruction, while minimum carries NaN propagation (slower; see
            # docs/kernels.md). A NaN candidate is thus never taken (it acts as +inf).
            out = jnp.where(cand < out, cand, out)
        return out

    init = jnp.full((n, k, k, k, B), jnp.inf, cost.dtype)
    return jax.lax.fori_loop(0, k * k, body, init)


def lattice_min_convolution(table, cost, k: int) -> jax.Array:
    """Min-plus correlation of child costs with a difference table over a k x k x k cube.

    ``out[a] = min_b cost[b] + table[a - b + (k - 1)]`` for every label a (per axis), the
    message a child sends to its parent under a translation-invariant pair cost.

    Args:
      table: (K**3, B) or (K, K, K, B) float, K = 2k - 1, pair cost per label difference
        (parent minus child) shifted by k - 1, C order; B problems on the last axis.
      cost: (k**3, B) or (k, k, k, B) child costs (its unary plus incoming messages).
      k: cube side, int >= 1.

    Returns:
      (k**3, B) messages, one per parent label.

    Raises:
      ValueError: on bad k or shapes.
    """
    k = _check_k(k)
    K = 2 * k - 1
    table = jnp.asarray(table)
    cost = jnp.asarray(cost)
    if cost.ndim not in (2, 4) or cost.shape[:-1] not in ((k**3,), (k, k, k)):
        raise ValueError(
            f"cost must have shape (k**3, B) or (k, k, k, B) for k = {k}, got {cost.shape}"
        )
    B = cost.shape[-1]
    if table.shape not in ((K**3, B), (K, K, K, B)):
        raise ValueError(
            f"table must have shape ({K**3}, {B}) or ({K}, {K}, {K}, {B}) "
            f"for k = {k} and cost {cost.shape}, got {table.shape}"
        )
    dtype = jnp.result_type(table.dtype, cost.dtype, jnp.float32)
    out = _minplus(
        table.astype(dtype).reshape(1, K, K, K, B), cost.astype(dtype).reshape(1, k, k, k, B), k
    )
    return out.reshape(k**3, B)


def _tree_min_sum_impl(unaries, tables, forest: LatticeForest, k: int):
    N, L, B = unaries.shape
    K = 2 * k - 1
    par = np.asarray(forest.parents)
    total = unaries
    for group in forest.upward:
        ch = np.asarray(group)
        n = len(ch)
        cst = total[ch].reshape(n, k, k, k, B)
        tab = tables[ch].reshape(n, K, K, K, B)
        msg = _minplus(tab, cst, k).reshape(n, L, B)
        total = total.at[par[ch]].add(msg)
    roots = np.asarray(forest.roots)
    root_total = total[roots]  # (R, L, B)
    emin = jnp.sum(jnp.min(root_total, axis=1), axis=0)
    labels = jnp.zeros((N, B), jnp.int32).at[roots].set(first_argmin(root_total, axis=1))
    grid = _grid(k)
    gj = jnp.asarray(grid)
    for group in forest.downward:
        ch = np.asarray(group)
        lp = labels[par[ch]]  # (n, B)
        diff = gj[lp][:, None] - gj[None, :, None] + (k - 1)  # (n, L, B, 3)
        idx = (diff[..., 0] * K + diff[..., 1]) * K + diff[..., 2]
        cand = total[ch] + jnp.take_along_axis(tables[ch], idx, axis=1)
        labels = labels.at[ch].set(first_argmin(cand, axis=1))
    return emin, labels


def lattice_tree_min_sum(unaries, pair_tables, parents, k: int):
    """Exact minimum-energy labelling of a forest of cube-labelled nodes, batched.

    Minimises ``sum_n unaries[n, l_n] + sum_{c non-root} pair_c(l_parents[c], l_c)`` with the
    difference-table pair costs of docs/kernels.md (``ops/lattice.py``), independently for each of B
    problems.

    Args:
      unaries: (N, k**3, B) float energies (lower is better; +inf allowed), B problems on
        the last axis.
      pair_tables: (N, (2k - 1)**3, B) float; row c is the table of the edge (parents[c], c),
        indexed by the per-axis label difference parent minus child plus k - 1, C order;
        rows of roots are ignored.
      parents: N host ints, -1 for roots (any number of roots, any node order).
      k: cube side, int >= 1.

    Returns:
      ``(min_energy, labels)``: (B,) the minimum summed over the forest's trees and (N, B)
      int32 minimising labels (ties: lowest label).

    Raises:
      ValueError: on a parent array that is not a forest, bad k, or mismatched shapes.
    """
    count_trace("lattice_tree_min_sum")
    k = _check_k(k)
    forest = lattice_forest(parents)
    n = len(forest.parents)
    K = 2 * k - 1
    unaries = jnp.asarray(unaries)
    pair_tables = jnp.asarray(pair_tables)
    if unaries.ndim != 3 or unaries.shape[:2] != (n, k**3):
        raise ValueError(
            f"unaries must have shape (N, k**3, B) = ({n}, {k**3}, B) for "
            f"{n} nodes and k = {k}, got {unaries.shape}"
        )
    B = unaries.shape[-1]
    if pair_tables.shape != (n, K**3, B):
        raise ValueError(
            f"pair_tables must have shape (N, (2k-1)**3, B) = ({n}, {K**3}, {B}),"
            f" got {pair_tables.shape}"
        )
    dtype = jnp.result_type(unaries.dtype, pair_tables.dtype, jnp.float32)
    return _tree_min_sum_impl(unaries.astype(dtype), pair_tables.astype(dtype), forest, k)


def lattice_dense_tables(pair_tables, k: int) -> jax.Array:
    """Expands difference tables (N, K**3, B) into dense tables (N, B, L, L) [parent, child].

    For checking against a dense tree solver (``ops.tree_min_sum``) on small k.
    """
    k = _check_k(k)
    K = 2 * k - 1
    g = _grid(k)
    diff = g[:, None, :] - g[None, :, :] + (k - 1)  # (parent, child, 3)
    idx = (diff[..., 0] * K + diff[..., 1]) * K + diff[..., 2]
    t = jnp.asarray(pair_tables)
    if t.ndim != 3 or t.shape[1] != K**3:
        raise ValueError(f"pair_tables must have shape (N, {K**3}, B), got {t.shape}")
    return jnp.moveaxis(t[:, idx], -1, 1)
