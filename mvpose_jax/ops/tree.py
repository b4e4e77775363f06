"""Exact max-product (and min-sum) on tree-structured graphical models, with backtracking."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.ops._argmax import first_argmax
from mvpose_jax.ops._parents import parent_array
from mvpose_jax.ops._tracing import count_trace

__all__ = [
    "TreeMaxProduct",
    "TreeStructure",
    "tree_structure",
    "tree_max_product",
    "tree_max_product_fn",
    "tree_backtrack",
    "tree_min_sum",
    "configuration_score",
]


@dataclasses.dataclass(frozen=True)
class TreeStructure:
    """Host-side description of a rooted tree, computed once from a parent array.

    Attributes:
      parents: tuple of N ints, -1 at the root.
      root: index of the root node.
      levels: tuple over depth 1, 2, ... of tuples of the nodes at that depth (sorted).
      order: all nodes in breadth-first (top-down) order, root first.
    """

    parents: tuple[int, ...]
    root: int
    levels: tuple[tuple[int, ...], ...]
    order: tuple[int, ...]

    @property
    def num_nodes(self) -> int:
        return len(self.parents)


def tree_structure(parents, num_nodes: int | None = None) -> TreeStructure:
    """Validates a parent array on the host and derives root, depth levels and order.

    Args:
      parents: host sequence or numpy array of N ints; ``parents[c]`` is the parent of node
        ``c`` and exactly one entry is -1 (the root).
      num_nodes: if given, the required length N.

    Returns:
      The :class:`TreeStructure`.

    Raises:
      ValueError: if ``parents`` is a traced value, not a 1-D integer sequence, has the
        wrong length, entries outside [-1, N), not exactly one root, a self-loop, or a
        cycle (some node does not reach the root).
    """
    p = parent_array(parents, num_nodes)
    n = p.shape[0]
    roots = np.flatnonzero(p == -1)
    if roots.size != 1:
        raise ValueError(
            f"parents must contain exactly one root (-1), got {roots.size}: {p.tolist()}"
        )
    root = int(roots[0])
    depth = np.full(n, -1, np.int64)
    depth[root] = 0
    children: list[list[int]] = [[] for _ in range(n)]
    for c in range(n):
        if p[c] >= 0:
            children[p[c]].append(c)
    order = [root]
    head = 0
    while head < len(order):
        u = order[head]
        head += 1
        for c in children[u]:
            depth[c] = depth[u] + 1
            order.append(c)
    if len(order) != n:
        missing = sorted(set(range(n)) - set(order))
        raise ValueError(
            f"parents is not a tree: nodes {missing} do not reach the root ({p.tolist()})"
        )
    max_depth = int(depth.max())
    levels = tuple(
        tuple(int(c) for c in np.flatnonzero(depth == d)) for d in range(1, max_depth + 1)
    )
    return TreeStructure(tuple(int(x) for x in p), root, levels, tuple(order))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TreeMaxProduct:
    """Result of the upward max-product pass; a pytree (vmappable, jittable).

    Shapes below are for one problem; under ``jax.vmap`` every array gains leading batch axes.

    Attributes:
      root_scores: (S,) float32, for every root state r the best total score of a
        configuration with the root in state r (the max-marginal at the root).
      beliefs: (N, S) float32, upward beliefs: unary (masked) plus the messages of all
        children, i.e. the best score of node c's subtree with c in each state.
      pairwise: the tables the pass was run on, as given (an (N, S, S) array or a tuple
        of N per-edge (S, S) arrays with None at the root; references, not copies), or
        None for :func:`tree_max_product_fn`.
      best_child: (N, S) int32 precomputed argmax table, or None when it is computed on
        demand from ``pairwise`` (see :attr:`argmax`).
      root: static int, the root node.
      parents: static tuple of N ints, the parent array.
    """

    root_scores: jax.Array
    beliefs: jax.Array
    pairwise: jax.Array | tuple | None
    best_child: jax.Array | None
    root: int = dataclasses.field(metadata=dict(static=True))
    parents: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def argmax(self) -> jax.Array:
        """(..., N, S) int32: ``argmax[c, sp]`` = best state of node c given its parent in sp.

        Ties go to the lowest state index. The root's row is 0. When the table was not
        precomputed this reads every pairwise table once more; :func:`tree_backtrack` does
        not need it.
        """
        if self.best_child is not None:
            return self.best_child
        rows = []
        for c in range(len(self.parents)):
            if c == self.root:
                rows.append(jnp.zeros(self.beliefs.shape[:-2] + self.beliefs.shape[-1:], jnp.int32))
                continue
            table = jnp.asarray(
                self.pairwise[c]
                if isinstance(self.pairwise, tuple)
                else self.pairwise[..., c, :, :]
            )
            # Child states leading (..., S_c, S_p), materialised so that XLA does not fuse
            # the transpose into the argmax: it then vectorises over the parent states.
            scores = jnp.swapaxes(table.astype(jnp.float32), -1, -2) + self.beliefs[..., c, :, None]
            rows.append(first_argmax(jax.lax.optimization_barrier(scores), axis=-2))
        return jnp.stack(rows, axis=-2)


def _check_float(name: str, x) -> jax.Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating array, got dtype {x.dtype}")
    return x


def _check_mask(state_mask, shape) -> jax.Array | None:
    if state_mask is None:
        return None
    m = jnp.asarray(state_mask)
    if m.shape != shape:
        raise ValueError(f"state_mask must have shape {shape} (N, S), got {m.shape}")
    if m.dtype != jnp.bool_:
        raise ValueError(f"state_mask must be boolean, got dtype {m.dtype}")
    return m


def _check_unaries(unaries) -> jax.Array:
    u = _check_float("unaries", unaries)
    if u.ndim != 2:
        raise ValueError(f"unaries must have shape (N, S), got {u.shape}")
    if u.shape[1] == 0:
        raise ValueError("unaries must have at least one state (S >= 1)")
    return u


def _masked_unaries(u: jax.Array, mask: jax.Array | None) -> jax.Array:
    u = u.astype(jnp.float32)
    if mask is not None:
        u = jnp.where(mask, u, -jnp.inf)
    return u


def _edge_table(pairwise, c: int) -> jax.Array:
    """(S, S) float32 table of edge (parents[c], c) from either pairwise layout."""
    table = pairwise[c]
    return table.astype(jnp.float32)


def _edge_row(pairwise, c: int, sp) -> jax.Array:
    """(S,) float32 row ``pairwise[c][sp, :]``, gathered without slicing out the table."""
    row = pairwise[c][sp] if isinstance(pairwise, tuple) else pairwise[c, sp]
    return row.astype(jnp.float32)


def _upward_impl(unaries, pairwise, mask, *, structure: TreeStructure):
    count_trace("tree_max_product")
    beliefs = _masked_unaries(unaries, mask)  # (N, S), updated level by level
    for level in reversed(structure.levels):
        # The messages of one depth read the beliefs as they stand before this depth, so
        # they are independent. The scatter into the parent row (rather than a plain add)
        # keeps every edge's reduction a fusion of its own on XLA:CPU (see module doc).
        messages = [jnp.max(_edge_table(pairwise, c) + beliefs[c][None, :], axis=-1) for c in level]
        # Children of one parent are added in increasing node order (deterministic sums).
        for c, message in zip(level, messages):
            beliefs = beliefs.at[structure.parents[c]].add(message)
    return beliefs[structure.root], beliefs


_upward = jax.jit(_upward_impl, static_argnames=("structure",))


def _check_pairwise(pairwise, n: int, s: int, root: int):
    """Validates either layout; returns an (N, S, S) array or a tuple with None at the root."""
    if isinstance(pairwise, (list, tuple)):
        if len(pairwise) != n:
            raise ValueError(f"pairwise sequence must have N = {n} entries, got {len(pairwise)}")
        tables = []
        for c, table in enumerate(pairwise):
            if c == root:
                tables.append(None)
                continue
            if table is None:
                raise ValueError(f"pairwise[{c}] is None but node {c} is not the root")
            t = _check_float(f"pairwise[{c}]", table)
            if t.shape != (s, s):
                raise ValueError(f"pairwise[{c}] must have shape (S, S) = {(s, s)}, got {t.shape}")
            tables.append(t)
        return tuple(tables)
    pw = _check_float("pairwise", pairwise)
    if pw.shape != (n, s, s):
        raise ValueError(f"pairwise must have shape (N, S, S) = {(n, s, s)}, got {pw.shape}")
    return pw


def tree_max_product(unaries, pairwise, parents, *, state_mask=None) -> TreeMaxProduct:
    """Exact max-marginals at the root of a tree-structured model (upward max-product).

    Args:
      unaries: (N, S) float, log-domain node scores (higher is better, -inf allowed).
      pairwise: (N, S, S) float, or a sequence of N per-edge (S, S) tables (the root's
        entry may be None); ``pairwise[c][sp, sc]`` is the score of node c in state sc
        with its parent ``parents[c]`` in state sp. The root's table is ignored. The
        sequence layout is several times faster on CPU for large S: XLA copies every
        slice of a stacked table before reducing it, while separate buffers are read in
        place.
      parents: host sequence / numpy array of N ints, exactly one -1 (the root).
      state_mask: optional (N, S) bool, False marks a padded state (score -inf).

    Returns:
      :class:`TreeMaxProduct` with ``root_scores`` (S,) (the maximum over all
      configurations with the root in each state), the upward ``beliefs`` (N, S), and
      what :func:`tree_backtrack` needs to decode a configuration.

    Raises:
      ValueError: on shape mismatches, a non-floating dtype, or ``parents`` not a tree.
    """
    u = _check_unaries(unaries)
    n, s = u.shape
    mask = _check_mask(state_mask, (n, s))
    structure = tree_structure(parents, n)
    pw = _check_pairwise(pairwise, n, s, structure.root)
    root_scores, beliefs = _upward(u, pw, mask, structure=structure)
    return TreeMaxProduct(
        root_scores=root_scores,
        beliefs=beliefs,
        pairwise=pw,
        best_child=None,
        root=structure.root,
        parents=structure.parents,
    )


def _upward_fn_impl(unaries, mask, *, structure: TreeStructure, pairwise_fn, block_size: int):
    count_trace("tree_max_product_fn")
    n, s = unaries.shape
    beliefs = _masked_unaries(unaries, mask)
    best_child = jnp.zeros((n, s), jnp.int32)
    num_blocks = -(-s // block_size)
    padded = num_blocks * block_size
    # Parent-state blocks; the tail of the last block repeats state S-1 and is cut off.
    sp_blocks = jnp.minimum(jnp.arange(padded, dtype=jnp.int32), s - 1).reshape(
        num_blocks, block_size
    )
    sc_idx = jnp.arange(s, dtype=jnp.int32)
    for c in reversed(structure.order[1:]):
        parent = structure.parents[c]
        child_belief = beliefs[c]

        def block(sp_idx, c=c, child_belief=child_belief):
            table = jnp.asarray(pairwise_fn(c, sp_idx, sc_idx))
            if table.shape != (block_size, s):
                raise ValueError(
                    f"pairwise_fn({c}, sp_idx, sc_idx) must return shape "
                    f"(block, S) = {(block_size, s)}, got {table.shape}"
                )
            scores = table.astype(jnp.float32) + child_belief[None, :]
            return jnp.max(scores, axis=-1), jnp.argmax(scores, axis=-1).astype(jnp.int32)

        if num_blocks == 1:
            msg, arg = block(sp_blocks[0])
        else:
            msg, arg = jax.lax.map(block, sp_blocks)
        beliefs = beliefs.at[parent].add(msg.reshape(-1)[:s])
        best_child = best_child.at[c].set(arg.reshape(-1)[:s])
    return beliefs[structure.root], beliefs, best_child


_upward_fn = jax.jit(_upward_fn_impl, static_argnames=("structure", "pairwise_fn", "block_size"))


def tree_max_product_fn(
    unaries,
    pairwise_fn: Callable[[int, jax.Array, jax.Array], jax.Array],
    parents,
    *,
    block_size: int | None = None,
    state_mask=None,
) -> TreeMaxProduct:
    """Tree max-product with pairwise scores computed blockwise on the fly.

    Same result as :func:`tree_max_product` (ties broken the same way), but the pairwise
    table of an edge is never materialised whole: for each edge, parent states are
    processed in blocks of ``block_size`` with a ``lax.map``, so at most a
    (block_size, S) table is alive at a time.

    Args:
      unaries: (N, S) float log-domain node scores.
      pairwise_fn: ``pairwise_fn(child, sp_idx, sc_idx) -> (B, S)`` float scores, where
        ``child`` is a static Python int (the child node c of edge (parents[c], c)),
        ``sp_idx`` (B,) int32 parent states and ``sc_idx`` (S,) int32 all child states
        (``arange(S)``); entry [i, j] is the score of c in state sc_idx[j] with its parent
        in sp_idx[i]. It must be traceable with jax and a stable (hashable) callable: a
        new function object per call recompiles.
      parents: host sequence of N ints with exactly one -1.
      block_size: parent states per block (1 <= block_size); None means S (one block).
      state_mask: optional (N, S) bool, False = padded state.

    Returns:
      :class:`TreeMaxProduct` with ``pairwise=None`` and a precomputed ``best_child``.

    Raises:
      ValueError: on bad shapes, a bad block size, or ``parents`` not a tree.
    """
    u = _check_unaries(unaries)
    n, s = u.shape
    mask = _check_mask(state_mask, (n, s))
    structure = tree_structure(parents, n)
    if block_size is None:
        block_size = s
    if (
        not isinstance(block_size, (int, np.integer))
        or isinstance(block_size, bool)
        or block_size < 1
    ):
        raise ValueError(f"block_size must be a positive int or None, got {block_size!r}")
    block_size = int(min(block_size, s))
    if not callable(pairwise_fn):
        raise ValueError("pairwise_fn must be callable")
    root_scores, beliefs, best_child = _upward_fn(
        u, mask, structure=structure, pairwise_fn=pairwise_fn, block_size=block_size
    )
    return TreeMaxProduct(
        root_scores=root_scores,
        beliefs=beliefs,
        pairwise=None,
        best_child=best_child,
        root=structure.root,
        parents=structure.parents,
    )


def _backtrack_impl(result: TreeMaxProduct, root_states):
    """(R,) root states → (N, R) states, all roots decoded together."""
    count_trace("tree_backtrack")
    structure = tree_structure(result.parents)
    parents = np.asarray(structure.parents)
    n = structure.num_nodes
    roots = jnp.asarray(root_states, jnp.int32)
    states = [None] * n  # per node, (R,) states: no scatter into a shared array
    states[structure.root] = roots
    for level in structure.levels:
        idx = np.asarray(level)
        sp = jnp.stack([states[parents[c]] for c in idx])  # (L, R)
        if result.best_child is not None:
            best = result.best_child[idx[:, None], sp]
        else:
            rows = jnp.stack([_edge_row(result.pairwise, int(c), sp[k]) for k, c in enumerate(idx)])
            scores = rows + result.beliefs[idx][:, None, :]  # (L, R, S)
            # States leading, materialised (the barrier keeps XLA from fusing the transpose
            # back into the argmax): the argmax then vectorises over the L x R decodes.
            best = first_argmax(jax.lax.optimization_barrier(jnp.moveaxis(scores, -1, 0)))
        for k, c in enumerate(idx):
            states[c] = best[k]
    return jnp.stack(states)


_backtrack = jax.jit(_backtrack_impl)


def tree_backtrack(result: TreeMaxProduct, root_state) -> jax.Array:
    """Decodes the best configuration of all nodes for chosen root states.

    Args:
      result: a single-problem :class:`TreeMaxProduct` (use ``jax.vmap`` for batches).
      root_state: the root's state, a scalar int, or (R,) ints to decode R configurations
        of one model at once (e.g. the top-k root states). The (R,) form equals
        ``jax.vmap(tree_backtrack, (None, 0))(result, ks)`` and is faster: all decodes
        share every step.

    Returns:
      (N,) int32 states, or (R, N) for (R,) root states; each configuration's score equals
      ``result.root_scores`` at its root state (ties resolved towards the lowest state
      index).

    Raises:
      ValueError: if ``result`` is batched (call it under ``jax.vmap``) or
        ``root_state`` has more than one axis.
    """
    if result.beliefs.ndim != 2:
        raise ValueError(
            f"tree_backtrack takes one problem (beliefs (N, S)), got beliefs of shape "
            f"{result.beliefs.shape}; vmap it over batched results"
        )
    if jnp.ndim(root_state) > 1:
        raise ValueError(f"root_state must be a scalar or (R,), got shape {jnp.shape(root_state)}")
    if jnp.ndim(root_state) == 0:
        return _backtrack(result, jnp.reshape(root_state, (1,)))[:, 0]
    return _backtrack(result, root_state).T


def configuration_score(unaries, pairwise, parents, states, *, state_mask=None) -> jax.Array:
    """Total score of one configuration: sum of unaries plus pairwise over tree edges.

    Args:
      unaries: (N, S) float.
      pairwise: (N, S, S) float or a sequence of N (S, S) tables (None at the root).
      parents: host sequence of N ints with exactly one -1.
      states: (N,) int states.
      state_mask: optional (N, S) bool.

    Returns:
      Scalar float32 (-inf if any chosen state is masked or scores -inf).
    """
    u = _check_unaries(unaries)
    n, s = u.shape
    structure = tree_structure(parents, n)
    mask = _check_mask(state_mask, (n, s))
    pw = _check_pairwise(pairwise, n, s, structure.root)
    states = jnp.asarray(states, jnp.int32)
    if states.shape != (n,):
        raise ValueError(f"states must have shape (N,) = {(n,)}, got {states.shape}")
    u = _masked_unaries(u, mask)
    total = jnp.sum(u[np.arange(n), states])
    for c in range(n):
        if c != structure.root:
            total = total + _edge_table(pw, c)[states[structure.parents[c]], states[c]]
    return total


def tree_min_sum(unaries, pairwise, parents, *, state_mask=None):
    """Exact minimum-energy configuration of a tree model (min-sum).

    Args:
      unaries: (N, S) float energies (lower is better; +inf allowed, -inf not).
      pairwise: (N, S, S) float or a sequence of N (S, S) tables (None at the root);
        ``pairwise[c][sp, sc]`` is the energy of c in state sc with its parent in state
        sp. The root's table is ignored.
      parents: host sequence of N ints with exactly one -1.
      state_mask: optional (N, S) bool, False = padded state (energy +inf).

    Returns:
      ``(min_energy, states)``: scalar float32 global minimum energy and (N,) int32 argmin
      configuration (ties towards the lowest state indices).
    """
    u = _check_unaries(unaries)
    n, s = u.shape
    structure = tree_structure(parents, n)
    pw = _check_pairwise(pairwise, n, s, structure.root)
    neg = tuple(None if t is None else -t for t in pw) if isinstance(pw, tuple) else -pw
    result = tree_max_product(-u, neg, parents, state_mask=state_mask)
    best = jnp.argmax(result.root_scores).astype(jnp.int32)
    return -result.root_scores[best], tree_backtrack(result, best)
