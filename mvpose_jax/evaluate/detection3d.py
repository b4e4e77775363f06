"""3D person detection: precision-recall over the detection scores and average precision.

One matcher, :func:`match_detections3d`, ranks the detections of a set of frames and marks
each a true or a false positive; :func:`detect3d` (the evaluator of a predictions file) and
:func:`detection_pr` (fused skeletons of the prior's Figure 4(b)) both use it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mvpose_jax.evaluate.match3d import MAX_DIST_MM, gt_skeletons, head_neck_distances
from mvpose_jax.evaluate.ranking import average_precision
from mvpose_jax.evaluate.results import as_dataset, parse_predictions3d
from mvpose_jax.skeleton import HEAD, NECK

__all__ = [
    "detect3d",
    "detection_pr",
    "format_detect3d",
    "match_detections3d",
    "precision_at_recall",
]

#: how the ground-truth person a detection takes is chosen among those within reach.
_CLOSEST = ("mean", "max")


def match_detections3d(
    truth: Sequence[tuple[np.ndarray, np.ndarray]],
    detections: Sequence[tuple[int, np.ndarray, np.ndarray, float]],
    *,
    max_dist_mm: float = MAX_DIST_MM,
    closest: str = "mean",
    inclusive: bool = True,
) -> tuple[list[int], np.ndarray, int, int]:
    """Ranks 3D detections and marks each a true or a false positive.

    Detections of all frames are sorted by decreasing score (stable: ties keep the order
    given); each is a true positive when its head and its neck are both within
    ``max_dist_mm`` (``<=`` when ``inclusive``, else ``<``) of a not yet matched
    ground-truth person of its frame; of several such people it takes the closest by the
    ``closest`` of its head and neck distances ("mean" or "max"; ties go to the lower
    index). A detection without a head or a neck is a false positive; ground-truth people
    without a head or a neck cannot be matched and are left out of the recall denominator.

    Args:
      truth: per frame, (joints (G, J, 3) mm, valid (G, J) bool) of its ground truth.
      detections: (frame index into ``truth``, joints (J, 3) mm in the truth's frame,
        valid (J,) bool, score) of every detection.
      max_dist_mm: head and neck distance a true positive needs.
      closest: "mean" (:func:`detect3d`'s rule) or "max" (the prior experiments' rule).
      inclusive: whether a distance of exactly ``max_dist_mm`` is within reach.

    Returns:
      (order: detection indices in ranking order, tp: (N,) bool in ranking order,
      num_gt: people with a head and a neck, num_gt_ignored: people without).
    """
    if closest not in _CLOSEST:
        raise ValueError(f"match_detections3d: closest must be one of {_CLOSEST}, got {closest!r}")
    usable, num_gt, ignored = [], 0, 0
    for gj, gv in truth:
        gv = np.asarray(gv, bool)
        ok = gv[:, HEAD] & gv[:, NECK]
        num_gt += int(ok.sum())
        ignored += int((~ok).sum())
        usable.append((np.asarray(gj)[ok], gv[ok], np.zeros(int(ok.sum()), bool)))
    order = sorted(range(len(detections)), key=lambda i: -detections[i][3])  # stable
    tp = np.zeros(len(detections), bool)
    for rank, i in enumerate(order):
        fi, joints, valid, _ = detections[i]
        gj, gv, taken = usable[fi]
        if len(gj) == 0:
            continue
        d = head_neck_distances(np.asarray(joints)[None], np.asarray(valid, bool)[None], gj, gv)
        d = d[0]
        ok = (np.all(d <= max_dist_mm, -1) if inclusive else np.all(d < max_dist_mm, -1)) & ~taken
        if ok.any():
            cost = d.mean(-1) if closest == "mean" else d.max(-1)
            taken[int(np.argmin(np.where(ok, cost, np.inf)))] = True
            tp[rank] = True
    return order, tp, num_gt, ignored


def _precision_recall(tp: np.ndarray, num_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """(precision, recall) after each ranked detection (recall 0 without ground truth)."""
    ctp = np.cumsum(tp)
    n = len(tp)
    precision = ctp / np.arange(1, n + 1) if n else np.zeros(0)
    recall = ctp / num_gt if num_gt else np.zeros(n)
    return precision, recall


def detect3d(gt, predictions, *, max_dist_mm: float = MAX_DIST_MM) -> dict:
    """3D person detection: precision-recall over scores and average precision.

    Predictions of all frames are sorted by decreasing score (stable); each is a true
    positive when its head and neck are both within ``max_dist_mm`` of a not-yet-matched
    ground-truth skeleton of its frame (the closest such one by mean head/neck distance is
    taken), else a false positive (:func:`match_detections3d`). AP:
    :func:`average_precision`. Ground-truth skeletons lacking a head or a neck cannot be
    matched by this rule and are left out of the recall denominator (``num_gt_ignored``).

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
    index = {fid: k for k, fid in enumerate(ds.frame_ids)}
    truth = [gt_skeletons(ds, fid) for fid in ds.frame_ids]
    dets = [(index[p.frame_id], p.joints, p.valid, p.score) for p in preds]
    order, tp, num_gt, ignored = match_detections3d(truth, dets, max_dist_mm=max_dist_mm)
    precision, recall = _precision_recall(tp, num_gt)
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


def detection_pr(
    truth: Sequence[tuple[np.ndarray, np.ndarray]],
    detections: Sequence[Sequence[dict]],
    *,
    tp_mm: float = MAX_DIST_MM,
    score_key: str = "score",
) -> dict:
    """Precision-recall of 3D detections given per frame (the prior's Figure 4(b)).

    :func:`match_detections3d` with the prior experiments' rule: head and neck both closer
    than ``tp_mm`` (strictly), the person taken the one with the smallest larger-of-the-two
    distance. AP: :func:`~mvpose_jax.evaluate.ranking.average_precision`.

    Args:
      truth: per frame, (joints (G, J, 3) room mm, valid (G, J)) of its ground truth.
      detections: per frame, a list of dicts with ``joints`` (J, 3) room mm, ``valid`` (J,)
        and the ranking score.
      tp_mm: head and neck must both be closer than this, mm.
      score_key: the ranking score of a detection.

    Returns:
      ``precision``, ``recall`` (lists over the ranked detections), ``ap``, ``num_gt``,
      ``num_det``, ``num_tp``, ``max_recall`` and ``precision_at_max_recall``.
    """
    dets = [
        (fi, d["joints"], d["valid"], d[score_key]) for fi, ds in enumerate(detections) for d in ds
    ]
    _, tp, num_gt, _ = match_detections3d(
        truth, dets, max_dist_mm=tp_mm, closest="max", inclusive=False
    )
    precision, recall = _precision_recall(tp, num_gt)
    return {
        "precision": precision.tolist(),
        "recall": recall.tolist(),
        "ap": average_precision(recall, precision),
        "num_gt": num_gt,
        "num_det": len(dets),
        "num_tp": int(tp.sum()),
        "max_recall": float(recall[-1]) if len(recall) else 0.0,
        "precision_at_max_recall": float(precision[-1]) if len(precision) else 0.0,
    }


def precision_at_recall(pr: dict, recall: float) -> float:
    """Highest precision reached at recall >= ``recall`` (NaN if never reached)."""
    p, r = np.asarray(pr["precision"]), np.asarray(pr["recall"])
    ok = r >= recall
    return float(p[ok].max()) if np.any(ok) else float("nan")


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
