"""Multi-view refinement of 3D skeletons (paper Sec. 3.3.2), solved exactly per label cube."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvpose_jax import geometry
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
    _project_views,
    energy,
    energy_terms,
    mean_part_lengths,
    prepare_maps,
)
from mvpose_jax.multiview.stages import (
    association_points,
    association_stage,
    build_tree,
    cube_stage,
    fixed_constant,
    initialise,
    label_offsets,
)
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS, TREE_EDGES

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
    tree = build_tree(fixed)
    B = joints.shape[0]
    X0, initialized, any_valid = initialise(jnp.asarray(joints, jnp.float32), valid)
    energy_fn = lambda x, l: energy(x, maps, rig, l, mu, config)
    e_init = jax.vmap(energy_fn)(X0, lambdas)
    # Seen by a view: a valid joint projecting inside some image.
    _, z, inside = _project_views(rig, X0)  # (V, B, J)
    ok_joint = valid & jnp.all(jnp.isfinite(joints), -1)
    seen = jnp.any(inside & (z > config.near_mm) & ok_joint[None], axis=(0, 2))
    active = any_valid & seen

    X = jnp.moveaxis(X0, 0, -1)  # (J, 3, B)
    lam = lambdas.T  # (2, B)
    const = fixed_constant(X, lam, mu, maps, rig, tree, config)
    stage_e = []
    # Stages are unrolled: a lax.scan over equal-k stages (one traced body, faster to
    # compile) gave wrong backtracking under an outer jax.vmap in jax 0.10.2.
    associated = jnp.zeros((B, NUM_JOINTS), bool)
    for n, (k, step) in enumerate(schedule):
        if n == 0 and association is not None:
            X, e, hyp = association_stage(
                X, lam, mu, maps, rig, k, step, tree, config, const, association
            )
            associated = associated.at[:, np.array(tree.free)].set(hyp.T)
        else:
            X, e = cube_stage(X, lam, mu, maps, rig, k, step, tree, config, const)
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
    tree = build_tree(fixed)
    X0, _, _ = initialise(jnp.asarray(joints, jnp.float32), valid)
    X = jnp.moveaxis(X0, 0, -1)
    pts, ok = association_points(X, mu, maps, rig, k, step, tree, config, association)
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
