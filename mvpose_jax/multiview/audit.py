"""Energy audit of the refinement: each term at the truth, the initial skeleton and every stage."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.multiview.energy import PreparedMaps, energy_terms
from mvpose_jax.multiview.refine import (
    DEFAULT_SETTINGS,
    PAPER_LAMBDAS,
    RefineSettings,
    refine_batch,
)
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["EnergyAudit", "audit_frame", "summarize_audits"]


@dataclasses.dataclass
class EnergyAudit:
    """One frame's skeletons, audited (N skeletons, S stages; energies are Eq. (2)).

    Attributes:
      energy_truth, energy_initial, energy_solution: (N,) the energy at the matched truth (its
        missing joints taken from the initial skeleton), at the initial skeleton and at the
        refinement's solution.
      terms: {"truth" | "initial" | "solution": {"conf" (N,), "depth" (N,), "pair" (N,)}}, the
        three weighted terms (λ1 Σ conf, λ2 Σ depth, Σ pair) of each energy.
      stage_joints: (S + 1, N, J, 3) the joints before the first and after every stage.
      error_mm: (S + 1, N) mean error over the truth's valid free joints after each stage.
      displacement_mm: (S, N) mean move of the free joints in each stage.
      support: (N,) supporting views of each skeleton.
      joint_error_mm: (S + 1, N, J) each joint's error after each stage, NaN where the
        truth lacks it or the joint is fixed.
      associated: (N, J) bool, joints whose first-stage label was an association
        hypothesis (all False without ``RefineSettings.association``).
      gross_truth_below: (N, J) float, for joints off by more than ``gross_mm`` initially:
        1 where the initial skeleton with that joint moved to its truth has a lower energy
        than the initial skeleton, else 0; NaN for the other joints.
    """

    energy_truth: np.ndarray
    energy_initial: np.ndarray
    energy_solution: np.ndarray
    terms: dict
    stage_joints: np.ndarray
    error_mm: np.ndarray
    displacement_mm: np.ndarray
    support: np.ndarray
    joint_error_mm: np.ndarray | None = None
    associated: np.ndarray | None = None
    gross_truth_below: np.ndarray | None = None


@jax.jit(static_argnames=("config",))
def _terms_batch(joints, maps, rig, lambdas, part_lengths, config):
    t = jax.vmap(lambda x: energy_terms(x, maps, rig, part_lengths, config))(joints)
    return {
        "conf": lambdas[0] * jnp.sum(t["conf"], -1),
        "depth": lambdas[1] * jnp.sum(t["depth"], -1),
        "pair": jnp.sum(t["pair"], -1),
    }


def audit_frame(
    init,
    init_valid,
    truth,
    truth_valid,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambdas=PAPER_LAMBDAS,
    settings: RefineSettings = DEFAULT_SETTINGS,
    *,
    support=None,
    pad_to: int = 8,
    gross_mm: float = 500.0,
    **changes,
) -> EnergyAudit:
    """Audits the refinement of one frame's skeletons that have a matched truth.

    The stages run one at a time (each from the previous one's joints, which is what the
    schedule does in one call), so every stage's joints are kept. Skeletons are padded to a
    multiple of ``pad_to`` so that frames with different counts share compiled programs.

    Args:
      init: (N, J, 3) initial skeletons, room mm; init_valid: (N, J) bool.
      truth: (N, J, 3) the truth matched to each skeleton, room mm; truth_valid: (N, J).
      maps, rig, lambdas, settings, changes: as for
        :func:`mvpose_jax.multiview.refine.refine_batch` (the polish is not audited:
        ``settings.polish_steps`` is not used).
      support: (N,) supporting views (for the summary's groups).
      gross_mm: initial joints this far from the truth are the audit's gross joints.
    """
    settings = settings.replace(**changes)
    part_lengths, config, fixed = settings.part_lengths, settings.config, settings.fixed
    init, init_valid, truth, truth_valid = _audit_inputs(init, init_valid, truth, truth_valid)
    n = len(init)
    lam = jnp.asarray(lambdas, jnp.float32)
    mu = None if part_lengths is None else jnp.asarray(part_lengths, jnp.float32)
    size = max(pad_to, -(-n // pad_to) * pad_to)
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], size - n, 0)])
    stage_joints, associated = _stage_by_stage(
        pad(init), pad(init_valid), n, maps, rig, lam, mu, settings
    )
    free = np.array([j not in fixed for j in range(NUM_JOINTS)])
    scored = truth_valid & free
    err = np.linalg.norm(stage_joints - truth[None], axis=-1)  # (S+1, N, J)
    with np.errstate(invalid="ignore"):
        error_mm = np.where(scored[None], err, 0).sum(-1) / np.maximum(scored.sum(-1), 1)
        disp = np.linalg.norm(np.diff(stage_joints, axis=0), axis=-1)[..., free].mean(-1)
    truth_full = np.where(truth_valid[..., None], truth, stage_joints[0])
    energy_args = (maps, rig, lam, mu, config)
    terms = {
        name: _padded_terms(pad(joints), n, energy_args)
        for name, joints in (
            ("truth", truth_full),
            ("initial", stage_joints[0]),
            ("solution", stage_joints[-1]),
        )
    }
    total = {k: sum(t.values()) for k, t in terms.items()}
    joint_err = np.where(scored[None], err, np.nan)
    # Each gross initial joint alone moved to its truth: does the energy prefer it?
    gross = np.where(scored, err[0], 0.0) > gross_mm
    gross_below = _gross_truth_below(
        stage_joints[0], truth, gross, total["initial"], size, energy_args
    )
    return EnergyAudit(
        energy_truth=total["truth"],
        energy_initial=total["initial"],
        energy_solution=total["solution"],
        terms=terms,
        stage_joints=stage_joints,
        error_mm=error_mm,
        displacement_mm=disp,
        support=np.ones(n, np.int64) if support is None else np.asarray(support, np.int64),
        joint_error_mm=joint_err,
        associated=associated,
        gross_truth_below=gross_below,
    )


def _audit_inputs(init, init_valid, truth, truth_valid):
    """The audit's inputs as (N, J, 3) float32 and (N, J) bool arrays (a truth joint that is
    not finite is not valid); the truths must match the skeletons one to one."""
    init = np.asarray(init, np.float32).reshape(-1, NUM_JOINTS, 3)
    init_valid = np.asarray(init_valid, bool).reshape(-1, NUM_JOINTS)
    truth = np.asarray(truth, np.float32).reshape(-1, NUM_JOINTS, 3)
    truth_valid = np.asarray(truth_valid, bool).reshape(-1, NUM_JOINTS) & np.all(
        np.isfinite(truth), -1
    )
    if truth.shape[0] != len(init):
        raise ValueError(f"audit_frame: {len(init)} skeletons but {truth.shape[0]} truths")
    return init, init_valid, truth, truth_valid


def _padded_terms(joints, n: int, energy_args) -> dict:
    """The energy's terms of padded skeletons, the first ``n`` kept (float64)."""
    maps, rig, lam, mu, config = energy_args
    t = jax.device_get(_terms_batch(jnp.asarray(joints), maps, rig, lam, mu, config))
    return {k: np.asarray(val, np.float64)[:n] for k, val in t.items()}


def _stage_by_stage(x, v, n: int, maps, rig, lam, mu, settings: RefineSettings):
    """The schedule's stages run one at a time on padded skeletons (the association, when
    set, in the first): ((S + 1, n, J, 3) joints before and after each stage, (n, J) which
    joints took an association label)."""
    stages = [x[:n]]
    associated = np.zeros((n, NUM_JOINTS), bool)
    for s, (k, step) in enumerate(settings.schedule):  # one stage at a time, no polish
        one = RefineSettings(
            part_lengths=mu,
            schedule=((k, step),),
            config=settings.config,
            fixed=settings.fixed,
            association=settings.association if s == 0 else None,
        )
        res = refine_batch(x, v, maps, rig, lam, one)
        if s == 0:
            associated = np.asarray(res.associated)[:n]
        x = np.asarray(res.joints, np.float32)
        v = np.ones_like(v)
        stages.append(x[:n])
    return np.stack(stages), associated


def _gross_truth_below(initial, truth, gross, energy_initial, size: int, energy_args):
    """(n, J): for each gross initial joint, 1 when moving that joint alone to its truth
    lowers the skeleton's energy, else 0 (NaN for the other joints); evaluated in padded
    batches of ``size`` skeletons. ``energy_args``: (maps, rig, lambdas, mu, config)."""
    maps, rig, lam, mu, config = energy_args
    below = np.full(gross.shape, np.nan)
    which = np.argwhere(gross)
    if not len(which):
        return below
    moved = initial[which[:, 0]].copy()
    moved[np.arange(len(which)), which[:, 1]] = truth[which[:, 0], which[:, 1]]
    e_moved = []
    for a in range(0, len(moved), size):
        chunk = moved[a : a + size]
        full = np.concatenate([chunk, np.repeat(chunk[-1:], size - len(chunk), 0)])
        t = jax.device_get(_terms_batch(jnp.asarray(full), maps, rig, lam, mu, config))
        e_moved.append(sum(np.asarray(val, np.float64) for val in t.values())[: len(chunk)])
    e_moved = np.concatenate(e_moved)
    below[which[:, 0], which[:, 1]] = (e_moved < energy_initial[which[:, 0]]).astype(np.float64)
    return below


def _joint_summary(audits: list[EnergyAudit], mask, gross_mm: float, near_mm: float) -> dict:
    """Gross initial joints and association labels of the skeletons ``mask`` selects."""
    je = np.concatenate([a.joint_error_mm for a in audits], axis=1)[:, mask]  # (S+1, n, J)
    assoc = np.concatenate([a.associated for a in audits])[mask]
    below = np.concatenate([a.gross_truth_below for a in audits])[mask]
    init, first, final = je[0], je[1], je[-1]
    scored = np.isfinite(init)
    gross = scored & (np.where(scored, init, 0) > gross_mm)
    won = assoc & scored
    share = lambda a, b: float(a.sum() / b.sum()) if b.sum() else float("nan")
    return {
        "joints": int(scored.sum()),
        "gross_initial": int(gross.sum()),
        "gross_truth_below_initial": share(np.nan_to_num(below) * gross, gross),
        "gross_final_within_near": share(
            gross & (np.nan_to_num(final, nan=np.inf) <= near_mm), gross
        ),
        "gross_final_still_gross": share(gross & (np.nan_to_num(final) > gross_mm), gross),
        "association_labels": int(won.sum()),
        "association_share": share(won, scored),
        "association_right": share(won & (np.nan_to_num(first, nan=np.inf) <= near_mm), won),
        "association_right_final": share(won & (np.nan_to_num(final, nan=np.inf) <= near_mm), won),
        "association_on_gross": share(won & gross, gross),
        "gross_share_initial": share(gross, scored),
        "gross_share_final": share(scored & (np.nan_to_num(final) > gross_mm), scored),
    }


def summarize_audits(
    audits: list[EnergyAudit], gross_mm: float = 500.0, near_mm: float = 100.0
) -> dict:
    """The audit's figures over many frames, overall and per supporting-view count.

    Returns:
      dict with, per group ("all", "1", "2", ...): ``skeletons``; ``truth_below_initial``
      (share whose truth has a lower energy than the initial skeleton);
      ``truth_below_solution`` (the solver could have gone lower at the truth: the energy
      is not at fault there); ``solution_closer`` (share whose solution is closer to the
      truth than the initial skeleton); mean errors before and after (mm); per stage the mean
      displacement and error; the mean of each term at truth / initial / solution; and
      ``joints``: the gross initial joints (> ``gross_mm``): how many, the share whose
      truth alone lowers the energy, the share that end within ``near_mm`` or still gross;
      the association labels: how many won, and the share right (within ``near_mm`` of the
      truth after the first stage, and at the end).
    """
    if not audits:
        raise ValueError("summarize_audits: no audits")
    cat = lambda f: np.concatenate([f(a) for a in audits])
    et, ei, es = (
        cat(lambda a: a.energy_truth),
        cat(lambda a: a.energy_initial),
        cat(lambda a: a.energy_solution),
    )
    err = np.concatenate([a.error_mm for a in audits], axis=1)  # (S+1, N)
    disp = np.concatenate([a.displacement_mm for a in audits], axis=1)
    support = cat(lambda a: a.support)
    terms = {
        w: {k: cat(lambda a, w=w, k=k: a.terms[w][k]) for k in ("conf", "depth", "pair")}
        for w in ("truth", "initial", "solution")
    }
    out = {}
    groups = {"all": np.ones(len(et), bool)}
    groups.update({str(s): support == s for s in sorted(set(support.tolist()))})
    for g, m in groups.items():
        if not m.any():
            continue
        out[g] = {
            "skeletons": int(m.sum()),
            "truth_below_initial": float(np.mean(et[m] < ei[m])),
            "truth_below_solution": float(np.mean(et[m] < es[m])),
            "solution_closer": float(np.mean(err[-1, m] < err[0, m])),
            "error_initial_mm": float(err[0, m].mean()),
            "error_solution_mm": float(err[-1, m].mean()),
            "stage_error_mm": err[:, m].mean(1).tolist(),
            "stage_displacement_mm": disp[:, m].mean(1).tolist(),
            "terms": {w: {k: float(v[m].mean()) for k, v in t.items()} for w, t in terms.items()},
            "joints": _joint_summary(audits, m, gross_mm, near_mm),
            "energy": {
                "truth": float(et[m].mean()),
                "initial": float(ei[m].mean()),
                "solution": float(es[m].mean()),
            },
        }
    return out
