"""Multi-view refinement of 3D skeletons (paper Sec. 3.3.2), solved exactly per label cube."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvpose_jax import geometry, ops
from mvpose_jax.multiview import associate
from mvpose_jax.multiview.associate import AssociationSettings
from mvpose_jax.multiview.energy import (
    DEFAULT_ENERGY_CONFIG,
    DEFAULT_PART_LENGTHS_MM,
    PAPER_LAMBDAS,
    EnergyConfig,
    PreparedMaps,
    _check_maps,
    _check_part_lengths,
    _is_concrete,
    _pair_cost,
    _project_views,
    _unary_costs_xyz,
    energy,
    energy_terms,
    mean_part_lengths,
    prepare_maps,
)
from mvpose_jax.skeleton import HEAD, LSHO, NECK, NUM_JOINTS, RSHO, TREE_EDGES

__all__ = [
    "AssociationSettings",
    "DEFAULT_PART_LENGTHS_MM",
    "FIXED_JOINTS",
    "PAPER_LAMBDAS",
    "PAPER_SCHEDULE",
    "DEFAULT_SETTINGS",
    "RefineSettings",
    "TREE_EDGES",
    "EnergyConfig",
    "PreparedMaps",
    "RefineResult",
    "energy",
    "energy_terms",
    "label_offsets",
    "mean_part_lengths",
    "prepare_maps",
    "refine",
    "refine_batch",
    "refine_grid",
    "refine_prepared",
    "association_labels",
]

#: the paper's label schedule, (k, step in mm): (3, 50 cm), (5, 10 cm), (7, 2 cm), (7, 1 cm).
PAPER_SCHEDULE: tuple[tuple[int, float], ...] = ((3, 500.0), (5, 100.0), (7, 20.0), (7, 10.0))
#: joints the refinement does not move (the paper keeps head and neck).
FIXED_JOINTS: tuple[int, ...] = (HEAD, NECK)


@dataclasses.dataclass(frozen=True, eq=False)
class RefineSettings:
    """How the refinement runs: everything but the skeletons, the maps, the rig and λ.

    One value for the keywords every solver (:func:`refine`, :func:`refine_batch`,
    :func:`refine_grid`, :func:`refine_prepared`) and the audit
    (:func:`mvpose_jax.multiview.audit.audit_frame`) take. ``part_lengths`` is data (it may
    be traced); the other fields are compile-time constants of the jitted solvers.

    Attributes:
      part_lengths: (9,) mean part lengths mm per ``TREE_EDGES`` edge, or None for
        :data:`DEFAULT_PART_LENGTHS_MM` (pass :func:`mean_part_lengths` of the training
        data).
      schedule: ((k, step_mm), ...) label cubes, coarse to fine.
      config: energy settings.
      fixed: joints kept in place (default head and neck).
      polish_steps: Adam steps of the continuous final stage (0 = off).
      polish_lr: Adam learning rate, mm per step.
      association: None (off: the program is the cube-only schedule), or
        :class:`~mvpose_jax.multiview.associate.AssociationSettings`: the first stage's
        label set of every free joint is then its cube plus up to H 3D hypotheses that the
        views' score-map peaks support (:mod:`mvpose_jax.multiview.associate`), solved
        exactly by dense tree min-sum over that union.
    """

    part_lengths: object = None
    schedule: tuple[tuple[int, float], ...] = PAPER_SCHEDULE
    config: EnergyConfig = DEFAULT_ENERGY_CONFIG
    fixed: tuple[int, ...] = FIXED_JOINTS
    polish_steps: int = 0
    polish_lr: float = 2.0
    association: AssociationSettings | None = None

    def replace(self, **changes) -> RefineSettings:
        """These settings with ``changes`` (field names; an unknown one is a TypeError)."""
        return dataclasses.replace(self, **changes) if changes else self


#: the solvers' default settings (the paper's schedule, head and neck fixed, no polish).
DEFAULT_SETTINGS = RefineSettings()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Output of the refinement (leading batch axes where batched).

    Attributes:
      joints: (..., J, 3) refined joints, room frame, mm.
      energy: (...) final energy E of ``joints``.
      initial_energy: (...) energy of the initial (missing-joint-initialised) skeleton.
      stage_energies: (..., S) energy after each discrete stage.
      discrete_energy: (...) energy after the last discrete stage (before polishing).
      polished: (...) bool, True where the continuous stage lowered the energy and was kept.
      initialized: (..., J) bool, joints that were missing and initialised.
      in_view: (...) bool, False where the skeleton was returned unchanged (no valid joint,
        or no valid joint projecting into any view).
      associated: (..., J) bool, joints whose first-stage label was an association
        hypothesis (all False without ``RefineSettings.association``).
    """

    joints: jax.Array
    energy: jax.Array
    initial_energy: jax.Array
    stage_energies: jax.Array
    discrete_energy: jax.Array
    polished: jax.Array
    initialized: jax.Array
    in_view: jax.Array
    associated: jax.Array


# --------------------------------------------------------------------------- validation


def _check_schedule(schedule) -> tuple[tuple[int, float], ...]:
    try:
        sched = tuple((int(k), float(s)) for k, s in schedule)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"refine: schedule must be a sequence of (k, step_mm), got {schedule!r}"
        ) from e
    if not sched:
        raise ValueError("refine: schedule is empty")
    for k, s in sched:
        if k < 1 or not np.isfinite(s) or s <= 0:
            raise ValueError(f"refine: bad schedule stage (k={k}, step={s}); need k >= 1, step > 0")
    return sched


def _check_lambdas(lambdas, batch_shape: tuple[int, ...] | None = None) -> jax.Array:
    lam = jnp.asarray(lambdas, jnp.float32)
    if lam.ndim == 0 or lam.shape[-1] != 2:
        raise ValueError(
            f"refine: lambdas must have a trailing axis of 2 (lambda1, lambda2), "
            f"got shape {lam.shape}"
        )
    if _is_concrete(lambdas) and _is_concrete(lam):
        arr = np.asarray(lam)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"refine: lambdas must be finite and >= 0, got {arr.tolist()}")
    return lam


# --------------------------------------------------------------------------- structure


@dataclasses.dataclass(frozen=True)
class _Tree:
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


def _build_tree(fixed: tuple[int, ...]) -> _Tree:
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
    return _Tree(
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


def _fixed_constant(X, lam, mu, maps, rig, tree: _Tree, config):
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


def _free_unaries(X, lam, mu, disp, maps, rig, tree: _Tree, config):
    """Unary costs (Jf, L, B) of every label of every free joint, folded edges included."""
    free = np.array(tree.free)
    px, py, pz = (X[free, a][:, None, :] + disp[None, :, a, None] for a in range(3))  # (Jf, L, B)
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


def _pair_tables(X, mu, k: int, step, tree: _Tree):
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


def _stage(
    X: jax.Array,
    lam: jax.Array,
    mu: jax.Array,
    maps: PreparedMaps,
    rig: geometry.Rig,
    k: int,
    step,
    tree: _Tree,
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
      const: (B,) :func:`_fixed_constant`.

    Returns:
      new X (J, 3, B) and the stage's minimum energy (B,).
    """
    disp = ops.cube_offsets(k, 1.0) * step  # (L, 3), the label order of ops.lattice
    free = np.array(tree.free)
    U = _free_unaries(X, lam, mu, disp, maps, rig, tree, config)  # (Jf, L, B)
    tables = _pair_tables(X, mu, k, step, tree)
    emin, lab = ops.lattice_tree_min_sum(U, tables, tree.slot_parents, k)
    new_free = X[free] + jnp.moveaxis(disp[lab], -1, 1)  # (Jf, 3, B)
    return X.at[free].set(new_free), const + emin


def _association_points(X, mu, maps, rig, k: int, step, tree: _Tree, config, assoc):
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


def _dense_forest_min_sum(U, pairs, slot_parents):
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


def _association_stage(X, lam, mu, maps, rig, k: int, step, tree: _Tree, config, const, assoc):
    """The exact first stage over each free joint's cube plus its hypotheses.

    Same energy as :func:`_stage` (unaries with the fixed joints' edges folded in, the
    part-length pair costs), on the union label set; dense (L, L) pair tables per edge and
    :func:`_dense_forest_min_sum`.

    Returns:
      new X (J, 3, B), the stage's minimum energy (B,), and (Jf, B) bool: the label is a
      hypothesis.
    """
    free = np.array(tree.free)
    pts, ok = _association_points(X, mu, maps, rig, k, step, tree, config, assoc)
    px, py, pz = pts[:, :, 0], pts[:, :, 1], pts[:, :, 2]  # (Jf, L, B)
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
    U = jnp.where(ok, U, jnp.inf)
    pairs = []
    for c, p in enumerate(tree.slot_parents):
        if p < 0:
            pairs.append(None)
            continue
        diff = pts[p][:, None] - pts[c][None]  # (Lp, Lc, 3, B)
        dist = jnp.sqrt(jnp.sum(jnp.square(diff), axis=2))
        pairs.append(jnp.abs(dist - mu[tree.slot_edges[c]]) * 1e-3)
    emin, lab = _dense_forest_min_sum(U, pairs, tree.slot_parents)
    new = jnp.take_along_axis(pts, lab[:, None, None, :], axis=1)[:, 0]  # (Jf, 3, B)
    return X.at[free].set(new), const + emin, lab >= k**3


def _initialise(joints: jax.Array, valid: jax.Array):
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


def _refine_core(
    joints,
    valid,
    maps,
    rig,
    lambdas,
    mu,
    *,
    schedule,
    config,
    fixed,
    polish_steps,
    polish_lr,
    association=None,
):
    """Batched refinement. joints (B, J, 3), valid (B, J), lambdas (B, 2)."""
    tree = _build_tree(fixed)
    B = joints.shape[0]
    X0, initialized, any_valid = _initialise(jnp.asarray(joints, jnp.float32), valid)
    energy_fn = lambda x, l: energy(x, maps, rig, l, mu, config)
    e_init = jax.vmap(energy_fn)(X0, lambdas)
    # Seen by a view: a valid joint projecting inside some image.
    _, z, inside = _project_views(rig, X0)  # (V, B, J)
    ok_joint = valid & jnp.all(jnp.isfinite(joints), -1)
    seen = jnp.any(inside & (z > config.near_mm) & ok_joint[None], axis=(0, 2))
    active = any_valid & seen

    X = jnp.moveaxis(X0, 0, -1)  # (J, 3, B)
    lam = lambdas.T  # (2, B)
    const = _fixed_constant(X, lam, mu, maps, rig, tree, config)
    stage_e = []
    # Stages are unrolled: a lax.scan over equal-k stages (one traced body, faster to
    # compile) gave wrong backtracking under an outer jax.vmap in jax 0.10.2.
    associated = jnp.zeros((B, NUM_JOINTS), bool)
    for n, (k, step) in enumerate(schedule):
        if n == 0 and association is not None:
            X, e, hyp = _association_stage(
                X, lam, mu, maps, rig, k, step, tree, config, const, association
            )
            associated = associated.at[:, np.array(tree.free)].set(hyp.T)
        else:
            X, e = _stage(X, lam, mu, maps, rig, k, step, tree, config, const)
        stage_e.append(e)
    Xd = jnp.moveaxis(X, -1, 0)
    e_disc = stage_e[-1]

    if polish_steps > 0:
        free_mask = jnp.zeros((NUM_JOINTS, 1), jnp.float32).at[np.array(tree.free)].set(1.0)
        Xp, ep = jax.vmap(
            lambda x, l: _polish(x, l, free_mask, maps, rig, mu, config, polish_steps, polish_lr)
        )(Xd, lambdas)
        e_disc_direct = jax.vmap(energy_fn)(Xd, lambdas)
        keep = ep < e_disc_direct
        X_final = jnp.where(keep[:, None, None], Xp, Xd)
        e_final = jnp.where(keep, ep, e_disc)
    else:
        keep = jnp.zeros((B,), bool)
        X_final, e_final = Xd, e_disc

    X_out = jnp.where(active[:, None, None], X_final, X0)
    e_out = jnp.where(active, e_final, e_init)
    stage_out = jnp.where(active[:, None], jnp.stack(stage_e, -1), e_init[:, None])
    return RefineResult(
        joints=X_out,
        energy=e_out,
        initial_energy=e_init,
        stage_energies=stage_out,
        discrete_energy=jnp.where(active, e_disc, e_init),
        polished=keep & active,
        initialized=initialized,
        in_view=active,
        associated=associated & active[:, None],
    )


def _polish(x, lam, free_mask, maps, rig, mu, config, steps, lr):
    """Adam on the continuous energy over the free joints; returns the best iterate."""
    tx = optax.adam(lr)
    f = lambda d: energy(x + free_mask * d, maps, rig, lam, mu, config)
    d0 = jnp.zeros_like(x)
    state0 = tx.init(d0)
    e0 = f(d0)

    def body(carry, _):
        d, st, best_d, best_e = carry
        e, g = jax.value_and_grad(f)(d)
        better = e < best_e
        best_d = jnp.where(better, d, best_d)
        best_e = jnp.where(better, e, best_e)
        g = jnp.nan_to_num(g)
        upd, st = tx.update(g, st, d)
        d = optax.apply_updates(d, upd)
        return (d, st, best_d, best_e), None

    (d, _, best_d, best_e), _ = jax.lax.scan(body, (d0, state0, d0, e0), None, length=steps)
    e_last = f(d)
    best_d = jnp.where(e_last < best_e, d, best_d)
    best_e = jnp.minimum(e_last, best_e)
    return x + free_mask * best_d, best_e


_STATIC = ("schedule", "config", "fixed", "polish_steps", "polish_lr", "association")
_refine_jit = jax.jit(_refine_core, static_argnames=_STATIC)


# --------------------------------------------------------------------------- public API


def _prep_inputs(joints, valid, maps, rig, lambdas, settings, batch_ndim):
    joints = jnp.asarray(joints, jnp.float32)
    if joints.ndim != batch_ndim + 2 or joints.shape[-2:] != (NUM_JOINTS, 3):
        want = "(J, 3)" if batch_ndim == 0 else "(N, J, 3)"
        raise ValueError(f"refine: joints must be {want} with J={NUM_JOINTS}, got {joints.shape}")
    valid = jnp.asarray(valid, bool)
    if valid.shape != joints.shape[:-1]:
        raise ValueError(
            f"refine: valid shape {valid.shape} does not match joints {joints.shape[:-1]}"
        )
    _check_maps(maps, rig)
    lam = _check_lambdas(lambdas)
    mu = _check_part_lengths(settings.part_lengths)
    sched = _check_schedule(settings.schedule)
    return joints, valid, lam, mu, sched


def _static(sched, settings: RefineSettings) -> dict:
    """The static (compile-time) arguments of the jitted solvers."""
    return dict(
        schedule=sched,
        config=settings.config,
        fixed=tuple(settings.fixed),
        polish_steps=int(settings.polish_steps),
        polish_lr=float(settings.polish_lr),
        association=_check_association(settings.association),
    )


def _check_association(association):
    if association is not None and not isinstance(association, AssociationSettings):
        raise ValueError(
            "refine: association must be None or an AssociationSettings, got "
            f"{type(association).__name__}"
        )
    return association


def refine_batch(
    joints,
    valid,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambdas=PAPER_LAMBDAS,
    settings: RefineSettings = DEFAULT_SETTINGS,
    **changes,
) -> RefineResult:
    """Refines N skeletons of one frame in one jitted call (the fast path).

    Args:
      joints: (N, J, 3) initial joints, room frame, mm.
      valid: (N, J) bool.
      maps: :func:`prepare_maps` of the frame.
      rig: the frame's cameras (V views matching the maps).
      lambdas: (2,) shared, or (N, 2) per skeleton, (lambda1, lambda2) >= 0.
      settings: :class:`RefineSettings` (part lengths, schedule, energy config, fixed
        joints, polish).
      **changes: :class:`RefineSettings` fields replacing those of ``settings``
        (``polish_steps=50``).

    Returns:
      :class:`RefineResult` with leading axis N.
    """
    settings = settings.replace(**changes)
    joints, valid, lam, mu, sched = _prep_inputs(joints, valid, maps, rig, lambdas, settings, 1)
    N = joints.shape[0]
    if lam.ndim == 1:
        lam = jnp.broadcast_to(lam, (N, 2))
    if lam.shape != (N, 2):
        raise ValueError(f"refine: lambdas must be (2,) or (N={N}, 2), got {lam.shape}")
    if N == 0:
        raise ValueError("refine: no skeletons (N = 0)")
    return _refine_jit(
        joints,
        valid,
        maps,
        rig,
        lam,
        mu,
        **_static(sched, settings),
    )


def refine_grid(
    joints,
    valid,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambda_grid,
    settings: RefineSettings = DEFAULT_SETTINGS,
    **changes,
) -> RefineResult:
    """Refines N skeletons for every (lambda1, lambda2) of a grid (G, 2) in one jitted call.

    The G x N problems are solved as one batch (equal to ``jax.vmap`` over the grid).

    Returns a :class:`RefineResult` with leading axes (G, N). ``settings`` and ``changes``
    as in :func:`refine_batch`.
    """
    settings = settings.replace(**changes)
    grid = _check_lambdas(lambda_grid)
    if grid.ndim != 2:
        raise ValueError(f"refine_grid: lambda_grid must be (G, 2), got {grid.shape}")
    joints = jnp.asarray(joints, jnp.float32)
    first = grid[0] if grid.shape[0] else (0.0, 0.0)
    _, _, _, mu, sched = _prep_inputs(joints, valid, maps, rig, first, settings, 1)
    return _refine_grid_jit(
        joints,
        jnp.asarray(valid, bool),
        maps,
        rig,
        grid,
        mu,
        **_static(sched, settings),
    )


def _grid_core(joints, valid, maps, rig, grid, mu, **static):
    # The grid is folded into the skeleton batch, the solver's vectorised (minor) axis: the
    # same result as jax.vmap over lambda (tested), but every min-plus step then works on
    # G * N problems at once instead of G stacked copies of N.
    G, N = grid.shape[0], joints.shape[0]
    out = _refine_core(
        jnp.tile(joints, (G, 1, 1)),
        jnp.tile(valid, (G, 1)),
        maps,
        rig,
        jnp.repeat(grid, N, axis=0),
        mu,
        **static,
    )
    return jax.tree.map(lambda a: a.reshape((G, N) + a.shape[1:]), out)


_refine_grid_jit = jax.jit(_grid_core, static_argnames=_STATIC)


def refine_prepared(
    joints,
    valid,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambdas=PAPER_LAMBDAS,
    settings: RefineSettings = DEFAULT_SETTINGS,
    **changes,
) -> RefineResult:
    """One skeleton (J, 3) with prepared maps; pure and vmappable (see :func:`refine_batch`)."""
    settings = settings.replace(**changes)
    joints, valid, lam, mu, sched = _prep_inputs(joints, valid, maps, rig, lambdas, settings, 0)
    if lam.shape != (2,):
        raise ValueError(f"refine: lambdas must be (2,) for one skeleton, got {lam.shape}")
    out = _refine_jit(
        joints[None],
        valid[None],
        maps,
        rig,
        lam[None],
        mu,
        **_static(sched, settings),
    )
    return jax.tree.map(lambda x: x[0], out)


def refine(
    joints,
    valid,
    score_maps,
    depth,
    rig: geometry.Rig,
    lambdas=PAPER_LAMBDAS,
    settings: RefineSettings = DEFAULT_SETTINGS,
    **changes,
) -> RefineResult:
    """Refines one skeleton from raw score maps and depth (team interface; jittable).

    Args:
      joints: (J, 3) room frame, mm.
      valid: (J,) bool.
      score_maps: (V, J, h, w) detector scores in [0, 1] at ``settings.config.stride``.
      depth: (V, H, W) depth, mm, 0 = no reading.
      rig: V cameras.
      lambdas: (2,) (lambda1, lambda2) >= 0.
      settings, changes: as in :func:`refine_batch`.

    Returns:
      :class:`RefineResult` without batch axes. For many skeletons of a frame, call
      :func:`prepare_maps` once and :func:`refine_batch`.
    """
    settings = settings.replace(**changes)
    maps = prepare_maps(score_maps, depth, settings.config)
    return refine_prepared(joints, valid, maps, rig, lambdas, settings)


def _labels_core(joints, valid, maps, rig, mu, *, k, step, config, fixed, association):
    tree = _build_tree(fixed)
    X0, _, _ = _initialise(jnp.asarray(joints, jnp.float32), valid)
    X = jnp.moveaxis(X0, 0, -1)
    pts, ok = _association_points(X, mu, maps, rig, k, step, tree, config, association)
    hyp = jnp.where(ok[:, k**3 :, None], pts[:, k**3 :], jnp.nan)  # (Jf, H, 3, B)
    out = jnp.full((NUM_JOINTS,) + hyp.shape[1:], jnp.nan, jnp.float32)
    out = out.at[np.array(tree.free)].set(hyp)
    return jnp.moveaxis(out, -1, 0)  # (B, J, H, 3)


_labels_jit = jax.jit(_labels_core, static_argnames=("k", "step", "config", "fixed", "association"))


def association_labels(
    joints, valid, maps: PreparedMaps, rig: geometry.Rig, settings: RefineSettings, **changes
) -> jax.Array:
    """The association hypotheses the first stage adds to each free joint's cube.

    Args:
      joints: (N, J, 3) initial joints, room mm; valid: (N, J) bool.
      maps, rig: as for :func:`refine_batch`.
      settings: with ``association`` set (ValueError otherwise).

    Returns:
      (N, J, H, 3) float32 room mm, NaN for padding slots and for the fixed joints (the
      labels after the cube, in the solver's order; the NumPy reference takes them).
    """
    settings = settings.replace(**changes)
    if settings.association is None:
        raise ValueError("association_labels: settings.association is None")
    joints, valid, _, mu, sched = _prep_inputs(joints, valid, maps, rig, (0.0, 0.0), settings, 1)
    k, step = sched[0]
    return _labels_jit(
        joints,
        valid,
        maps,
        rig,
        mu,
        k=k,
        step=step,
        config=settings.config,
        fixed=tuple(settings.fixed),
        association=_check_association(settings.association),
    )
