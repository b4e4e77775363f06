"""3D errors of several prediction sets on the same matched skeletons, with paired intervals."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mvpose_jax.evaluate.match3d import MAX_DIST_MM, gt_skeletons, match_frame3d
from mvpose_jax.evaluate.results import as_dataset, parse_predictions3d
from mvpose_jax.skeleton import FLIP_PERM, LELB, LHIP, LSHO, LWRI, RELB, RHIP, RSHO, RWRI
from mvpose_jax.stats import bootstrap_ratio, bootstrap_ratio_difference

__all__ = [
    "PAIRED_GROUPS",
    "SIDES",
    "error_intervals",
    "error_spread",
    "median_difference",
    "paired_errors3d",
    "truth_paired_errors3d",
]

#: how a prediction's left/right labels are read: as predicted, or re-assigned by the truth.
SIDES = ("labelled", "shoulders")

#: joints of each part group of Table 2 (avg: every refined joint, all but head and neck).
PAIRED_GROUPS = {
    "Shld": (LSHO, RSHO),
    "Hip": (LHIP, RHIP),
    "Elbow": (LELB, RELB),
    "Wrist": (LWRI, RWRI),
    "avg": (LSHO, RSHO, LHIP, RHIP, LELB, RELB, LWRI, RWRI),
}


def _side_errors(joints, valid, truth, truth_valid, sides: str) -> np.ndarray:
    """(10,) joint errors (mm, NaN where either lacks the joint) with the prediction's
    left/right labels as given or, for ``sides="shoulders"``, swapped wholesale when the
    swapped shoulders lie closer to the truth's (the paper's side-agnostic reading)."""
    both = valid & truth_valid
    err = np.where(both, np.linalg.norm(joints - truth, axis=-1), np.nan)
    if sides == "labelled":
        return err
    fj, fv = joints[FLIP_PERM], valid[FLIP_PERM]
    fboth = fv & truth_valid
    ferr = np.where(fboth, np.linalg.norm(fj - truth, axis=-1), np.nan)
    sh = [LSHO, RSHO]
    if np.all(both[sh]) and np.all(fboth[sh]) and ferr[sh].sum() < err[sh].sum():
        return ferr
    return err


def _match(preds, gt_joints, gt_valid, max_dist_mm: float) -> list[tuple[int, int]]:
    """errors3d's matching of one frame's parsed predictions to its truth."""
    return match_frame3d(
        np.stack([p.joints for p in preds]),
        np.stack([p.valid for p in preds]),
        [p.score for p in preds],
        gt_joints,
        gt_valid,
        max_dist_mm,
    )


def paired_errors3d(
    gt,
    predictions: Mapping[str, list],
    reference: str,
    *,
    max_dist_mm: float = MAX_DIST_MM,
    sides: str = "labelled",
) -> list[dict]:
    """Per skeleton of ``predictions[reference]`` matched to the truth (errors3d's rule), the
    per-joint errors of every prediction set at the same index of the same frame.

    The sets must list the same skeletons in the same order (e.g. the fused skeletons before
    and after refinement, which keeps head and neck): the match of the reference set decides
    for all of them, so their differences are paired.

    ``sides="shoulders"`` ignores the predicted left/right labels as the paper's Table 2
    discussion does: each prediction is read with its labels swapped wherever that brings
    both shoulders closer to the truth's (decided per set and skeleton). It measures how much
    of the error is side labelling; the default reads the labels as predicted.

    Returns:
      [{"frame_id", "support", "errors": {name: (10,) mm, NaN where a side lacks the joint}}].
    """
    ds = as_dataset(gt)
    if sides not in SIDES:
        raise ValueError(f"paired_errors3d: sides must be one of {SIDES}, got {sides!r}")
    if reference not in predictions:
        raise ValueError(f"paired_errors3d: no prediction set named {reference!r}")
    parsed = {k: parse_predictions3d(ds, p, need_support=True) for k, p in predictions.items()}
    n = {k: len(v) for k, v in parsed.items()}
    if len(set(n.values())) > 1:
        raise ValueError(f"paired_errors3d: the prediction sets differ in length {n}")
    by_frame: dict[str, list[int]] = {}
    for i, p in enumerate(parsed[reference]):
        by_frame.setdefault(p.frame_id, []).append(i)
    out = []
    for fid in ds.frame_ids:
        idx = by_frame.get(fid, [])
        if not idx:
            continue
        gj, gv = gt_skeletons(ds, fid)
        ref = [parsed[reference][i] for i in idx]
        for pi, gi in _match(ref, gj, gv, max_dist_mm):
            errors = {}
            for name, preds in parsed.items():
                p = preds[idx[pi]]
                if p.frame_id != fid:
                    raise ValueError(
                        f"paired_errors3d: set {name!r} lists frame {p.frame_id} where "
                        f"{reference!r} lists {fid}"
                    )
                errors[name] = _side_errors(p.joints, p.valid, gj[gi], gv[gi], sides)
            out.append({"frame_id": fid, "support": int(ref[pi].support), "errors": errors})
    return out


def truth_paired_errors3d(
    gt,
    predictions: Mapping[str, list],
    support_from: str,
    *,
    max_dist_mm: float = MAX_DIST_MM,
) -> list[dict]:
    """Per annotated 3D person that every prediction set matches (errors3d's rule, each set
    matched on its own), the per-joint errors of each set's skeleton: paired by the truth,
    for sets that list different skeletons (e.g. the outputs of two models).

    Args:
      gt: the ground truth (path, dict or dataset).
      predictions: {name: 3D predictions (path or list)}.
      support_from: the set whose skeleton's supporting views give the record's
        ``support`` (the others' are in ``supports``).

    Returns:
      [{"frame_id", "support", "supports": {name: int}, "errors": {name: (10,) mm}}], in
      frame order and, within a frame, the truth's order; a person some set misses is left
      out.
    """
    ds = as_dataset(gt)
    if support_from not in predictions:
        raise ValueError(f"truth_paired_errors3d: no prediction set named {support_from!r}")
    by_frame: dict[str, dict[str, list]] = {}
    for name, preds in predictions.items():
        for p in parse_predictions3d(ds, preds, need_support=True):
            by_frame.setdefault(p.frame_id, {}).setdefault(name, []).append(p)
    out = []
    for fid in ds.frame_ids:
        sets = by_frame.get(fid, {})
        if len(sets) < len(predictions):
            continue
        gj, gv = gt_skeletons(ds, fid)
        owner: dict[str, dict[int, object]] = {}
        for name, preds in sets.items():
            owner[name] = {gi: preds[pi] for pi, gi in _match(preds, gj, gv, max_dist_mm)}
        for gi in range(len(gj)):
            if not all(gi in owner[n] for n in predictions):
                continue
            picked = {n: owner[n][gi] for n in predictions}
            out.append(
                {
                    "frame_id": fid,
                    "support": int(picked[support_from].support),
                    "supports": {n: int(p.support) for n, p in picked.items()},
                    "errors": {
                        n: _side_errors(p.joints, p.valid, gj[gi], gv[gi], "labelled")
                        for n, p in picked.items()
                    },
                }
            )
    return out


def _support_groups(records: list[dict]):
    """("all", every record), then ("1", the one-view records), ("2", ...), ... (non-empty)."""
    if records:
        yield "all", records
    for x in sorted({r["support"] for r in records}):
        yield str(x), [r for r in records if r["support"] == x]


def error_intervals(
    records: list[dict], columns, reference: str, *, n_boot: int = 2000, seed: int = 0
) -> dict:
    """Mean error (cm) of each column per support ("all", "1", ...) and part group, with a 95 %
    bootstrap interval over skeletons and the paired difference ``column - reference``.

    Returns:
      {support: {"skeletons", "parts": {group: {column: (est, lo, hi), "c - ref": ...}}}}.
    """
    out = {}
    for s, recs in _support_groups(records):
        group = {"skeletons": len(recs), "parts": {}}
        for g, joints in PAIRED_GROUPS.items():
            cols = {}
            for c in columns:
                e = np.array([r["errors"][c][list(joints)] for r in recs]) / 10.0
                ok = np.isfinite(e)
                cols[c] = (np.where(ok, e, 0).sum(1), ok.sum(1))
            cell = {c: bootstrap_ratio(*cols[c], n_boot=n_boot, seed=seed) for c in cols}
            for c in columns:
                if c != reference:
                    cell[f"{c} - {reference}"] = bootstrap_ratio_difference(
                        *cols[c], *cols[reference], n_boot=n_boot, seed=seed
                    )
            group["parts"][g] = cell
        out[s] = group
    return out


def error_spread(records: list[dict], columns, *, gross_mm: float = 500.0) -> dict:
    """How the avg† joint errors spread, per support ("all", "1", ...) and column: median and
    90th percentile (cm) and the share of joints off by more than ``gross_mm`` (a joint on
    the wrong limb or person, beyond the refinement's reach), over every refined joint.

    Returns:
      {support: {"joints": n, column: {"median", "p90", "gross_share"}}}.
    """
    joints = list(PAIRED_GROUPS["avg"])
    out = {}
    for s, recs in _support_groups(records):
        cell = {}
        for c in columns:
            e = np.concatenate([r["errors"][c][joints] for r in recs])
            e = e[np.isfinite(e)]
            cell["joints"] = int(e.size)
            cell[c] = {
                "median": float(np.median(e) / 10) if e.size else float("nan"),
                "p90": float(np.percentile(e, 90) / 10) if e.size else float("nan"),
                "gross_share": float(np.mean(e > gross_mm)) if e.size else float("nan"),
            }
        out[s] = cell
    return out


def median_difference(
    records: list[dict], column: str, reference: str, *, n_boot: int = 2000, seed: int = 0
) -> dict:
    """Median avg† joint error of ``column`` minus that of ``reference`` (cm), per support
    ("all", "1", ...), over the joints both have, with a 95 % bootstrap interval that
    resamples skeletons (their joints move together, so the pairing is kept).

    Returns:
      {support: (estimate, low, high)}.
    """
    joints = list(PAIRED_GROUPS["avg"])
    rng = np.random.default_rng(seed)
    out = {}
    for s, recs in _support_groups(records):
        pairs = []
        for r in recs:
            a, b = r["errors"][column][joints], r["errors"][reference][joints]
            ok = np.isfinite(a) & np.isfinite(b)
            if ok.any():
                pairs.append((a[ok] / 10.0, b[ok] / 10.0))
        if not pairs:
            continue
        a_all = np.concatenate([p[0] for p in pairs])
        b_all = np.concatenate([p[1] for p in pairs])
        est = float(np.median(a_all) - np.median(b_all))
        boots = np.empty(n_boot)
        for i in range(n_boot):
            pick = rng.integers(0, len(pairs), len(pairs))
            boots[i] = np.median(np.concatenate([pairs[k][0] for k in pick])) - np.median(
                np.concatenate([pairs[k][1] for k in pick])
            )
        lo, hi = np.percentile(boots, [2.5, 97.5])
        out[s] = (est, float(lo), float(hi))
    return out
