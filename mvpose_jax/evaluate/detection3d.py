"""3D person detection: precision-recall over the prediction scores and average precision."""

from __future__ import annotations

import numpy as np

from mvpose_jax.evaluate.match3d import MAX_DIST_MM, gt_skeletons, head_neck_distances
from mvpose_jax.evaluate.ranking import average_precision
from mvpose_jax.evaluate.results import as_dataset, parse_predictions3d
from mvpose_jax.skeleton import HEAD, NECK

__all__ = ["detect3d", "format_detect3d"]


def detect3d(gt, predictions, *, max_dist_mm: float = MAX_DIST_MM) -> dict:
    """3D person detection: precision-recall over scores and average precision.

    Predictions of all frames are sorted by decreasing score (stable); each is a true
    positive when its head and neck are both within ``max_dist_mm`` of a not-yet-matched
    ground-truth skeleton of its frame (the closest such one by mean head/neck distance is
    taken), else a false positive. AP: :func:`average_precision`. Ground-truth skeletons
    lacking a head or a neck cannot be matched by this rule and are left out of the recall
    denominator (``num_gt_ignored``).

    Args:
      gt: MVOR annotation path, dict or :class:`MVORDataset`.
      predictions: path of a JSON predictions list, or the list itself.
      max_dist_mm: head and neck distance a true positive needs.

    Returns:
      dict with ``ap`` (in [0, 1]), ``precision``, ``recall`` and ``scores`` (one entry per
      prediction in ranking order), ``tp`` flags, ``num_gt``, ``num_gt_ignored``,
      ``num_predictions``, ``num_tp``, ``max_recall``, ``max_dist_mm``.
    """
    ds = as_dataset(gt)
    preds = parse_predictions3d(ds, predictions, need_support=False)
    gts, num_gt, ignored = {}, 0, 0
    for fid in ds.frame_ids:
        gj, gv = gt_skeletons(ds, fid)
        usable = gv[:, HEAD] & gv[:, NECK]
        ignored += int((~usable).sum())
        num_gt += int(usable.sum())
        gts[fid] = (gj[usable], gv[usable], np.zeros(int(usable.sum()), bool))
    order = sorted(range(len(preds)), key=lambda i: -preds[i].score)  # stable
    tp = np.zeros(len(preds), bool)
    for rank, i in enumerate(order):
        p = preds[i]
        gj, gv, taken = gts[p.frame_id]
        if len(gj) == 0:
            continue
        d = head_neck_distances(p.joints[None], p.valid[None], gj, gv)[0]
        ok = np.all(d <= max_dist_mm, axis=-1) & ~taken
        if ok.any():
            cost = np.where(ok, d.mean(-1), np.inf)
            taken[int(np.argmin(cost))] = True
            tp[rank] = True
    ctp = np.cumsum(tp)
    precision = ctp / np.arange(1, len(preds) + 1) if len(preds) else np.zeros(0)
    recall = ctp / num_gt if num_gt else np.zeros(len(preds))
    return {
        "ap": average_precision(recall, precision),
        "precision": precision.tolist(),
        "recall": recall.tolist(),
        "scores": [preds[i].score for i in order],
        "tp": tp.tolist(),
        "num_gt": num_gt,
        "num_gt_ignored": ignored,
        "num_predictions": len(preds),
        "num_tp": int(tp.sum()),
        "max_recall": float(recall[-1]) if len(recall) else 0.0,
        "max_dist_mm": float(max_dist_mm),
    }


def format_detect3d(result: dict) -> str:
    """AP, counts and the precision at a few recall levels."""
    lines = [
        f"3D detection (TP: head and neck within {result['max_dist_mm'] / 10:g} cm)",
        f"AP = {result['ap']:.3f}   predictions {result['num_predictions']}, "
        f"TP {result['num_tp']}, ground truth {result['num_gt']} "
        f"(+{result['num_gt_ignored']} without head/neck), "
        f"max recall {result['max_recall']:.3f}",
    ]
    if result["num_predictions"]:
        lines.append(f"{'recall':>8} {'precision':>10}")
        for target in (0.1, 0.3, 0.5, 0.7, 0.9):
            r = np.asarray(result["recall"])
            p = np.asarray(result["precision"])
            hit = np.flatnonzero(r >= target)
            if hit.size:
                lines.append(f"{target:>8.1f} {p[hit[0] :].max():>10.3f}")
    return "\n".join(lines)
