"""3D part localisation error by number of supporting views (the paper's Table 2)."""

from __future__ import annotations

import numpy as np

from mvpose_jax.evaluate.match3d import MAX_DIST_MM, gt_skeletons, match_frame3d
from mvpose_jax.evaluate.results import Prediction3D, as_dataset, parse_predictions3d
from mvpose_jax.skeleton import ERROR3D_GROUPS, LHIP, LR_PAIRS, NUM_JOINTS, RHIP

__all__ = ["ERROR_PARTS", "MVOR_PARTS", "errors3d", "format_errors3d"]

ERROR_PARTS = ("Head", "Neck", "Shld", "Hip", "Elbow", "Wrist")
MVOR_PARTS = ("Shoulder", "Hip", "Elbow", "Wrist")


def _matched_errors(ds, preds: list[Prediction3D], max_dist_mm: float):
    """Per matched skeleton (support, per-joint error (10,) mm, NaN where a side lacks the
    joint, hip-centre error mm or NaN), and the number of ground-truth skeletons."""
    by_frame: dict[str, list[Prediction3D]] = {}
    for p in preds:
        by_frame.setdefault(p.frame_id, []).append(p)
    records: list[tuple[int, np.ndarray, float]] = []
    num_gt = 0
    for fid in ds.frame_ids:
        gj, gv = gt_skeletons(ds, fid)
        num_gt += len(gj)
        fp = by_frame.get(fid, [])
        if not fp:
            continue
        pj = np.stack([p.joints for p in fp])
        pv = np.stack([p.valid for p in fp])
        for pi, gi in match_frame3d(pj, pv, [p.score for p in fp], gj, gv, max_dist_mm):
            both = pv[pi] & gv[gi]
            err = np.where(both, np.linalg.norm(pj[pi] - gj[gi], axis=-1), np.nan)
            hips = both[LHIP] and both[RHIP]
            hip_c = (
                np.linalg.norm(
                    (pj[pi, LHIP] + pj[pi, RHIP]) / 2 - (gj[gi, LHIP] + gj[gi, RHIP]) / 2
                )
                if hips
                else np.nan
            )
            records.append((fp[pi].support, err, hip_c))
    return records, num_gt


def _stats_cm(errors_mm: list[float]) -> dict:
    e = np.asarray(errors_mm, np.float64) / 10.0
    if e.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(e.mean()), "std": float(e.std()), "n": int(e.size)}


def _part_stats(errs: np.ndarray) -> dict:
    """Mean ± std (cm) per part of (S, 10) joint errors; ``avg``: all but head and neck."""
    parts = {}
    for name in ERROR_PARTS:
        vals = errs[:, list(ERROR3D_GROUPS[name])].reshape(-1)
        parts[name] = _stats_cm(vals[~np.isnan(vals)].tolist())
    body = [j for name in ERROR_PARTS[2:] for j in ERROR3D_GROUPS[name]]
    vals = errs[:, body].reshape(-1)
    parts["avg"] = _stats_cm(vals[~np.isnan(vals)].tolist())
    return parts


def _mean_cm(x) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[~np.isnan(x)]
    return float(x.mean() / 10) if x.size else None


def _mvor_mpjpe(errs: np.ndarray, hip_c: np.ndarray) -> dict:
    """MVOR's MPJPE columns (cm, ``eval_mpjp_error_3dpose.m``) of (S, 10) joint errors and
    (S,) hip-centre errors: left/right means averaged, the hip centre, their mean."""
    mvor = {}
    for name, (l, r) in zip(
        ("Shoulder", "Elbow", "Wrist"), (LR_PAIRS[0], LR_PAIRS[2], LR_PAIRS[3])
    ):
        ml, mr = _mean_cm(errs[:, l]), _mean_cm(errs[:, r])
        mvor[name] = None if ml is None or mr is None else (ml + mr) / 2
    mvor["Hip"] = _mean_cm(hip_c)
    have = [mvor[k] for k in MVOR_PARTS if mvor[k] is not None]
    mvor["Average"] = float(np.mean(have)) if len(have) == len(MVOR_PARTS) else None
    return {k: mvor[k] for k in (*MVOR_PARTS, "Average")}


def _summarize(recs) -> dict:
    errs = np.array([r[1] for r in recs]).reshape(-1, NUM_JOINTS)
    hip_c = np.array([r[2] for r in recs])
    return {"count": len(recs), "parts": _part_stats(errs), "mvor": _mvor_mpjpe(errs, hip_c)}


def errors3d(gt, predictions, *, max_dist_mm: float = MAX_DIST_MM) -> dict:
    """3D part localisation error by number of supporting views (the paper's Table 2).

    Per frame, predictions are matched one-to-one to the ground truth by
    :func:`~mvpose_jax.evaluate.match3d.match_frame3d` (head and neck both within
    ``max_dist_mm``). Per part: Euclidean error in cm, mean ± std over the matched
    skeletons' joints that both sides have, pooling a part's left and right joints;
    ``avg`` pools all parts but head and neck. Grouped by ``support`` (1, 2, 3, ...) with
    each group's share of the matched skeletons. Also MVOR's MPJPE variant: Shoulder /
    Elbow / Wrist = mean of the left and right joints' mean errors, Hip = error of the hip
    centre, Average = mean of those four.

    Args:
      gt: MVOR annotation path, dict or :class:`MVORDataset`.
      predictions: path of a JSON predictions list, or the list itself (each with
        ``support``).
      max_dist_mm: head and neck distance a match needs.

    Returns:
      dict with ``groups`` (support as a string → ``count``, ``share`` (percent of matched
      skeletons), ``parts`` (``Head Neck Shld Hip Elbow Wrist avg`` → ``mean``/``std`` in cm
      and ``n`` joint errors), ``mvor`` (``Shoulder Hip Elbow Wrist Average`` in cm)), the same
      under ``all`` for every matched skeleton, and counts ``num_predictions``,
      ``num_matched``, ``num_gt``, ``num_unmatched_predictions``, ``num_missed_gt``.
    """
    ds = as_dataset(gt)
    preds = parse_predictions3d(ds, predictions, need_support=True)
    records, num_gt = _matched_errors(ds, preds, max_dist_mm)
    groups = {}
    for s in sorted({r[0] for r in records}):
        recs = [r for r in records if r[0] == s]
        g = _summarize(recs)
        g["share"] = 100.0 * len(recs) / len(records)
        groups[str(s)] = g
    return {
        "groups": groups,
        "all": _summarize(records) | {"share": 100.0 if records else 0.0},
        "num_predictions": len(preds),
        "num_matched": len(records),
        "num_gt": num_gt,
        "num_unmatched_predictions": len(preds) - len(records),
        "num_missed_gt": num_gt - len(records),
        "max_dist_mm": float(max_dist_mm),
    }


def _pm(s: dict) -> str:
    return "    -    " if s["mean"] is None else f"{s['mean']:4.1f} ± {s['std']:4.1f}"


def format_errors3d(result: dict) -> str:
    """Paper-style Table 2 plus the MVOR MPJPE variant."""
    keys = list(result["groups"])
    cols = [
        (
            f"{k} view{'s' if k != '1' else ''} ({result['groups'][k]['share']:.0f}%)",
            result["groups"][k],
        )
        for k in keys
    ] + [("all", result["all"])]
    w = 15
    lines = [
        "3D part localisation error (cm), mean ± std, by number of supporting views",
        f"{'Part':<7}" + "".join(f"{c:>{w}}" for c, _ in cols),
    ]
    for name in (*ERROR_PARTS, "avg"):
        label = "avg†" if name == "avg" else name
        lines.append(f"{label:<7}" + "".join(f"{_pm(g['parts'][name]):>{w}}" for _, g in cols))
    lines.append("† all parts but head and neck")
    lines.append(
        f"matched {result['num_matched']} of {result['num_predictions']} predictions; "
        f"{result['num_gt']} ground-truth skeletons, {result['num_missed_gt']} missed"
    )
    lines.append("")
    lines.append("MVOR MPJPE (cm)" + " " * 3 + "".join(f"{c:>9}" for c in (*MVOR_PARTS, "Average")))
    for label, g in cols:
        vals = "".join(
            f"{'-' if g['mvor'][c] is None else format(g['mvor'][c], '.1f'):>9}"
            for c in (*MVOR_PARTS, "Average")
        )
        lines.append(f"{label:<18}{vals}")
    return "\n".join(lines)
