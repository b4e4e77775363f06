"""The exact stages of the refinement (paper Sec. 3.3.2): the tree over the free joints, a
label cube's stage solved by min-sum on the lattice, the association stage over each joint's
cube plus its hypotheses (dense min-sum), and the start for missing joints.

Used by :mod:`mvpose_jax.multiview.refine`, which composes them into the coarse-to-fine
schedule; shared with its benchmarks and tests.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry, ops
from mvpose_jax.multiview import associate
from mvpose_jax.multiview.energy import (
    EnergyConfig,
    PreparedMaps,
    _pair_cost,
    _unary_costs_xyz,
)
from mvpose_jax.skeleton import HEAD, LSHO, NECK, NUM_JOINTS, RSHO, TREE_EDGES

__all__ = [
    "Tree",
    "association_points",
    "association_stage",
    "build_tree",
    "cube_stage",
    "dense_forest_min_sum",
    "fixed_constant",
    "free_unaries",
    "initialise",
    "label_offsets",
    "pair_tables",
]


@dataclasses.dataclass(frozen=True)
class Tree:
    """Host-side (static) structure of the free-joint forest.

    Free joints are indexed by their slot (position in ``free``); ``slot_parents`` is the
    forest over slots handed to :func:`ops.lattice_tree_min_sum`.
    """

    free: tuple[int, ...]  # free joint ids
    fixed: tuple[int, ...]
    free_edges: tuple[tuple[int, int, int], ...]  # (edge id, parent, child), both free
    folded: tuple[tuple[int, int, int], ...]  # (edge id, fixed joint, free joint)
    const_edges: tuple[int, ...]  # both ends fixed
    slot_parents: tuple[int, ...]  # per slot: slot of its free parent, or -1
    slot_edges: tuple[int, ...]  # per slot: the edge to its free parent, or -1


def build_tree(fixed: tuple[int, ...]) -> Tree:
    fixed = tuple(sorted(set(int(f) for f in fixed)))
    free = tuple(j for j in range(NUM_JOINTS) if j not in fixed)
    free_edges, folded, const_edges = [], [], []
    for e, (p, c) in enumerate(TREE_EDGES):
        if p in fixed and c in fixed:
            const_edges.append(e)
        elif p in fixed:
            folded.append((e, p, c))
        elif c in fixed:
            folded.append((e, c, p))
        else:
            free_edges.append((e, p, c))
    slot = {j: n for n, j in enumerate(free)}
    slot_parents, slot_edges = [-1] * len(free), [-1] * len(free)
    for e, p, c in free_edges:
        slot_parents[slot[c]] = slot[p]
        slot_edges[slot[c]] = e
    return Tree(
        free,
        fixed,
        tuple(free_edges),
        tuple(folded),
        tuple(const_edges),
        tuple(slot_parents),
        tuple(slot_edges),
    )


def label_offsets(k: int, step: float) -> np.ndarray:
    """(k**3, 3) float32 displacements (mm) of a k x k x k cube centred on 0, C order."""
    return np.asarray(ops.cube_offsets(k, step))


# --------------------------------------------------------------------------- stages


def fixed_constant(X, lam, mu, maps, rig, tree: Tree, config):
    """Energy terms that no stage changes: fixed joints' unaries, fixed-fixed edges. (B,)"""
    B = X.shape[-1]
    const = jnp.zeros((B,), jnp.float32)
    if tree.fixed:
        fixed = np.array(tree.fixed)
        fconf, fdepth = _unary_costs_xyz(
            X[fixed, 0], X[fixed, 1], X[fixed, 2], tree.fixed, maps, rig, config
        )
        const = const + jnp.sum(lam[0] * fconf + lam[1] * fdepth, axis=0)
    for e in tree.const_edges:
        p, c = TREE_EDGES[e]
        const = const + _pair_cost(X[p].T, X[c].T, mu[e])
    return const


def _label_unaries(px, py, pz, X, lam, mu, maps, rig, tree: Tree, config):
    """Unary costs (Jf, L, B) of the free joints' labels at (px, py, pz), the part-length
    costs of the edges folded from fixed joints included."""
    conf, depth = _unary_costs_xyz(px, py, pz, tree.free, maps, rig, config)
    U = lam[0] * conf + lam[1] * depth
    slot = {j: n for n, j in enumerate(tree.free)}
    for e, fj, j in tree.folded:
        n = slot[j]
        dist = jnp.sqrt(
            jnp.square(px[n] - X[fj, 0])
            + jnp.square(py[n] - X[fj, 1])
            + jnp.square(pz[n] - X[fj, 2])
        )
        U = U.at[n].add(jnp.abs(dist - mu[e]) * 1e-3)
    return U


def free_unaries(X, lam, mu, disp, maps, rig, tree: Tree, config):
    """Unary costs (Jf, L, B) of every label of every free joint, folded edges included."""
    free = np.array(tree.free)
    px, py, pz = (X[free, a][:, None, :] + disp[None, :, a, None] for a in range(3))  # (Jf, L, B)
    return _label_unaries(px, py, pz, X, lam, mu, maps, rig, tree, config)


def pair_tables(X, mu, k: int, step, tree: Tree):
    """Pair costs (Jf, (2k-1)**3, B) over label differences for every free slot's edge.

    Row c is | ||(X_p - X_c) + d * step|| - mu_e | / 1000 for every per-axis label difference
    d = (parent - child) in [-(k-1), k-1]**3 (C order); rows of roots are zeros.
    """
    K = 2 * k - 1
    free = np.array(tree.free)
    par = np.array([free[p] if p >= 0 else free[c] for c, p in enumerate(tree.slot_parents)])
    is_edge = np.array([e >= 0 for e in tree.slot_edges])
    mu_slot = mu[np.maximum(np.array(tree.slot_edges), 0)] * jnp.asarray(is_edge, jnp.float32)
    # Label differences (parent - child) in [-(k-1), k-1]**3: the offsets of a K-cube.
    dgrid = ops.cube_offsets(K, 1.0) * step  # (K**3, 3)
    base = X[par] - X[free]  # (Jf, 3, B)
    sq = sum(jnp.square(base[:, a, None, :] + dgrid[None, :, a, None]) for a in range(3))
    tables = jnp.abs(jnp.sqrt(sq) - mu_slot[:, None, None]) * 1e-3
    return jnp.where(jnp.asarray(is_edge)[:, None, None], tables, 0.0)


def cube_stage(
    X: jax.Array,
    lam: jax.Array,
    mu: jax.Array,
    maps: PreparedMaps,
    rig: geometry.Rig,
    k: int,
    step,
    tree: Tree,
    config: EnergyConfig,
    const: jax.Array,
):
    """One exact label-cube stage for a batch.

    The free joints form a forest (the fixed neck's edges fold into the shoulders'
    unaries); :func:`ops.lattice_tree_min_sum` solves it exactly over all ``k**3`` labels.

    Args:
      X: (J, 3, B) current joints, mm, batch minor.
      lam: (2, B).
      step: label spacing, mm (static or traced).
      const: (B,) :func:`fixed_constant`.

    Returns:
      new X (J, 3, B) and the stage's minimum energy (B,).
    """
    disp = ops.cube_offsets(k, 1.0) * step  # (L, 3), the label order of ops.lattice
    free = np.array(tree.free)
    U = free_unaries(X, lam, mu, disp, maps, rig, tree, config)  # (Jf, L, B)
    tables = pair_tables(X, mu, k, step, tree)
    emin, lab = ops.lattice_tree_min_sum(U, tables, tree.slot_parents, k)
    new_free = X[free] + jnp.moveaxis(disp[lab], -1, 1)  # (Jf, 3, B)
    return X.at[free].set(new_free), const + emin


def association_points(X, mu, maps, rig, k: int, step, tree: Tree, config, assoc):
    """The association stage's labels: points (Jf, L, 3, B) and validity (Jf, L, B).

    Labels 0 .. k**3 - 1 are the cube around each free joint (the order of
    :func:`ops.cube_offsets`), the H after them the joint's hypotheses
    (:func:`associate.select_hypotheses`, padding invalid).
    """
    free = np.array(tree.free)
    B = X.shape[-1]
    disp = ops.cube_offsets(k, 1.0) * step  # (Lc, 3)
    cube = X[free][:, None] + disp[None, :, :, None]  # (Jf, Lc, 3, B)
    pool = associate.hypothesis_pool(maps, rig, tree.free, config, assoc)
    anchors, chain = associate.anchor_structure(tree.fixed, tree.free, mu)
    hyp, hvalid = associate.select_hypotheses(
        pool, X[anchors], assoc.radius_factor * chain, int(assoc.hypotheses)
    )
    pts = jnp.concatenate([cube, hyp], 1)
    ok = jnp.concatenate([jnp.ones((len(free), k**3, B), bool), hvalid], 1)
    return pts, ok


def dense_forest_min_sum(U, pairs, slot_parents):
    """Exact min-sum over a forest with dense pair tables, batch minor.

    Args:
      U: (n, L, B) unaries (+inf = label not allowed).
      pairs: per slot, (L, L, B) table [parent label, child label] or None for roots.
      slot_parents: host tuple of n parent slots (-1 = root).

    Returns:
      (B,) minimum energy and (n, B) int32 labels (ties: the lowest label).
    """
    n = len(slot_parents)
    depth = [0] * n
    for s in range(n):
        p = slot_parents[s]
        while p >= 0:
            depth[s] += 1
            p = slot_parents[p]
    order = sorted(range(n), key=lambda s: -depth[s])  # children before parents
    total = [U[s] for s in range(n)]
    best = {}
    for c in order:
        p = slot_parents[c]
        if p < 0:
            continue
        cand = pairs[c] + total[c][None]  # (Lp, Lc, B)
        best[c] = jnp.argmin(cand, axis=1).astype(jnp.int32)
        total[p] = total[p] + jnp.min(cand, axis=1)
    lab = [None] * n
    emin = 0.0
    for r in (s for s in range(n) if slot_parents[s] < 0):
        lab[r] = jnp.argmin(total[r], axis=0).astype(jnp.int32)
        emin = emin + jnp.min(total[r], axis=0)
    for c in reversed(order):
        p = slot_parents[c]
        if p >= 0:
            lab[c] = jnp.take_along_axis(best[c], lab[p][None], 0)[0]
    return emin, jnp.stack(lab)


def association_stage(X, lam, mu, maps, rig, k: int, step, tree: Tree, config, const, assoc):
    """The exact first stage over each free joint's cube plus its hypotheses.

    Same energy as :func:`cube_stage` (unaries with the fixed joints' edges folded in, the
    part-length pair costs), on the union label set; dense (L, L) pair tables per edge and
    :func:`dense_forest_min_sum`.

    Returns:
      new X (J, 3, B), the stage's minimum energy (B,), and (Jf, B) bool: the label is a
      hypothesis.
    """
    free = np.array(tree.free)
    pts, ok = association_points(X, mu, maps, rig, k, step, tree, config, assoc)
    px, py, pz = pts[:, :, 0], pts[:, :, 1], pts[:, :, 2]  # (Jf, L, B)
    U = _label_unaries(px, py, pz, X, lam, mu, maps, rig, tree, config)
    U = jnp.where(ok, U, jnp.inf)
    pairs = []
    for c, p in enumerate(tree.slot_parents):
        if p < 0:
            pairs.append(None)
            continue
        diff = pts[p][:, None] - pts[c][None]  # (Lp, Lc, 3, B)
        dist = jnp.sqrt(jnp.sum(jnp.square(diff), axis=2))
        pairs.append(jnp.abs(dist - mu[tree.slot_edges[c]]) * 1e-3)
    emin, lab = dense_forest_min_sum(U, pairs, tree.slot_parents)
    new = jnp.take_along_axis(pts, lab[:, None, None, :], axis=1)[:, 0]  # (Jf, 3, B)
    return X.at[free].set(new), const + emin, lab >= k**3


def initialise(joints: jax.Array, valid: jax.Array):
    """Fills missing joints (docs/refine.md). joints (B, J, 3), valid (B, J) → same + flags."""
    valid = valid & jnp.all(jnp.isfinite(joints), -1)
    X = jnp.where(valid[..., None], joints, 0.0)
    any_valid = jnp.any(valid, -1)
    mean_all = jnp.sum(X, 1) / jnp.maximum(jnp.sum(valid, -1), 1)[:, None]
    sh = valid[:, [LSHO, RSHO]]
    sh_mean = (
        jnp.sum(X[:, [LSHO, RSHO]] * sh[..., None], 1) / jnp.maximum(jnp.sum(sh, -1), 1)[:, None]
    )
    neck_fill = jnp.where(
        jnp.any(sh, -1)[:, None], sh_mean, jnp.where(valid[:, HEAD, None], X[:, HEAD], mean_all)
    )
    X = X.at[:, NECK].set(jnp.where(valid[:, NECK, None], X[:, NECK], neck_fill))
    for p, c in TREE_EDGES:  # top-down order
        X = X.at[:, c].set(jnp.where(valid[:, c, None], X[:, c], X[:, p]))
    return X, ~valid, any_valid
