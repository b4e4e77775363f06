"""The paper's Figure 4 protocols: leave-one-day-out cross-validation of the prior.

* :func:`figure4a` — accuracy of the prior in telling real from spurious single-view
  skeletons against the number of auto-context layers, with and without flip
  augmentation. For every fold (one recording day held out), one forest per flip setting
  is trained on the other days with ``max_layers`` layers, and the held-out accuracy of
  every layer (threshold 0.5) is measured; the curves are the mean over folds.
* :func:`figure4b` — 3D clinician detection after cross-view fusion with and without the
  prior. For every fold the prior (flip augmentation on, ``n_layers`` layers, the
  ``test_layer``-th used) is trained on the other days and applied to the held-out day;
  the skeletons it keeps (probability >= ``threshold``) are fused per frame, and so are all
  skeletons for the "no prior" curve. A fused skeleton is a true positive when its head and
  its neck are both within ``tp_mm`` of a not yet matched ground-truth person of its frame
  (greedy by descending score over the whole test set, as in VOC/COCO detection); a fused
  skeleton without a head or neck position is a false positive; ground truth without a
  head or neck position cannot be matched and is not counted.

The fused skeletons are ranked by their score: the highest single-view detection score of
their supporting skeletons ("no prior" and "prior"), or the highest prior probability of
their supporting skeletons ("prior, ranked by P"). AP is the area under the
precision-recall curve with VOC's all-point interpolation.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.prior.features import skeleton_features
from mvpose_jax.prior.forest import AutoContextForest
from mvpose_jax.skeleton import HEAD, NECK


@dataclasses.dataclass
class SkeletonTable:
    """All single-view skeletons of a set of frames, one row each.

    Attributes:
      features: (N, F) prior features.
      labels: (N,) bool.
      frame: (N,) index of the frame in the list given to :func:`skeleton_table`.
      view: (N,) view index.
      index: (N,) index within its view's list.
      day: (N,) recording day.
      spurious: (N,) bool (known for ``gt_noisy`` only).
    """

    features: np.ndarray
    labels: np.ndarray
    frame: np.ndarray
    view: np.ndarray
    index: np.ndarray
    day: np.ndarray
    spurious: np.ndarray

    def subset(self, mask) -> SkeletonTable:
        return SkeletonTable(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    def __len__(self) -> int:
        return int(self.labels.shape[0])


def skeleton_table(frames) -> SkeletonTable:
    """Stacks the skeletons of :class:`~mvpose_jax.prior.sources.FrameSkeletons` frames."""
    cols = {k: [] for k in ("features", "labels", "frame", "view", "index", "day", "spurious")}
    for fi, fr in enumerate(frames):
        for vs in fr.views:
            n = len(vs)
            if n == 0:
                continue
            cols["features"].append(skeleton_features(vs.joints_room, vs.valid, vs.scores))
            cols["labels"].append(vs.labels)
            cols["frame"].append(np.full(n, fi))
            cols["view"].append(np.full(n, vs.view))
            cols["index"].append(np.arange(n))
            cols["day"].append(np.full(n, fr.day))
            cols["spurious"].append(vs.spurious)
    if not cols["labels"]:
        raise ValueError("skeleton_table: the frames hold no skeletons")
    return SkeletonTable(**{k: np.concatenate(v) for k, v in cols.items()})


def _forest(
    cfg, *, flip: bool, n_layers: int, test_layer: int | None = None, seed_offset: int = 0
) -> AutoContextForest:
    return AutoContextForest(
        n_layers=n_layers,
        n_estimators=cfg.n_estimators,
        max_depth=cfg.max_depth,
        seed=int(cfg.seed) + seed_offset,
        flip_augment=flip,
        n_folds=cfg.n_folds,
        test_layer=test_layer,
        min_samples_leaf=cfg.min_samples_leaf,
        n_jobs=cfg.n_jobs,
    )


def _check_days(table: SkeletonTable) -> list[int]:
    days = sorted(int(d) for d in np.unique(table.day))
    if len(days) < 2:
        raise ValueError(f"cross-validation over days needs at least 2 days, got {days}")
    return days


def figure4a(table: SkeletonTable, forest_cfg, *, max_layers: int, flips=(False, True)) -> dict:
    """Leave-one-day-out accuracy per auto-context layer (see module docstring).

    Returns:
      metrics: ``accuracy[flip_key]`` (max_layers,) mean over folds, ``per_fold`` details,
      ``majority_baseline`` (accuracy of always predicting the training majority class).
    """
    days = _check_days(table)
    out = {
        "days": days,
        "layers": list(range(1, max_layers + 1)),
        "per_fold": [],
        "accuracy": {},
        "majority_baseline": 0.0,
    }
    acc = {flip: [] for flip in flips}
    base = []
    for k, day in enumerate(days):
        train, test = table.subset(table.day != day), table.subset(table.day == day)
        fold = {
            "test_day": day,
            "num_train": len(train),
            "num_test": len(test),
            "test_positive_rate": float(test.labels.mean()) if len(test) else 0.0,
        }
        majority = bool(train.labels.mean() >= 0.5)
        base.append(float(np.mean(test.labels == majority)) if len(test) else np.nan)
        for flip in flips:
            forest = _forest(forest_cfg, flip=flip, n_layers=max_layers, seed_offset=k)
            forest.fit(train.features, train.labels, groups=train.frame)
            p = forest.predict_all_layers(test.features)
            a = np.mean((p >= 0.5) == test.labels[None], axis=1)
            acc[flip].append(a)
            fold[f"accuracy_flip_{flip}"] = a.tolist()
        out["per_fold"].append(fold)
    for flip in flips:
        out["accuracy"][f"flip_{flip}"] = np.nanmean(np.stack(acc[flip]), axis=0).tolist()
    out["majority_baseline"] = float(np.nanmean(base))
    return out


def prior_probabilities(
    table: SkeletonTable, forest_cfg, *, n_layers: int, test_layer: int, flip: bool = True
) -> np.ndarray:
    """(N,) leave-one-day-out prior probabilities: each day scored by a forest of the others."""
    days = _check_days(table)
    prob = np.full(len(table), np.nan)
    for k, day in enumerate(days):
        test = table.day == day
        train = table.subset(~test)
        forest = _forest(
            forest_cfg, flip=flip, n_layers=n_layers, test_layer=test_layer, seed_offset=k
        )
        forest.fit(train.features, train.labels, groups=train.frame)
        prob[test] = forest.predict_proba(table.features[test])
    return prob


def fuse_frames(frames, keep_fn, *, threshold_mm: float, prob=None):
    """Fuses every frame; ``keep_fn(frame_index, view, index) -> bool`` selects skeletons.

    Returns:
      per frame, a list of dicts with ``joints`` (J, 3) room mm, ``valid``, ``score``
      (highest detection score of the members), ``prob_score`` (highest prior probability
      of the members, or NaN), ``num_support``, ``views``.
    """
    from mvpose_jax.data.types import Skeleton3D
    from mvpose_jax.multiview.fuse import fuse

    out = []
    for fi, fr in enumerate(frames):
        per_view, probs = [], {}
        for vs in fr.views:
            kept = []
            for i in range(len(vs)):
                if not keep_fn(fi, vs.view, i):
                    continue
                kept.append(
                    Skeleton3D(vs.joints_room[i], vs.valid[i], float(vs.scores[i]), (vs.view,))
                )
                probs[(vs.view, len(kept) - 1)] = np.nan if prob is None else prob(fi, vs.view, i)
            per_view.append(kept)
        fused = fuse(per_view, threshold_mm=threshold_mm)
        out.append(
            [
                {
                    "joints": f.joints,
                    "valid": f.valid,
                    "score": float(f.score),
                    "prob_score": float(max(probs[m] for m in f.members)),
                    "num_support": f.num_support,
                    "views": f.views,
                }
                for f in fused
            ]
        )
    return out


def detection_pr(frames, fused, *, tp_mm: float = 300.0, score_key: str = "score") -> dict:
    """Precision-recall of fused 3D detections (see module docstring for the rule).

    Args:
      frames: the :class:`~mvpose_jax.prior.sources.FrameSkeletons` (their 3D ground truth).
      fused: per frame, the output of :func:`fuse_frames`.
      tp_mm: head and neck must both be closer than this, mm.
      score_key: the ranking score of a detection.

    Returns:
      ``precision``, ``recall`` (arrays over the ranked detections), ``ap``,
      ``num_gt``, ``num_det``, ``num_tp``, ``max_recall`` and ``precision_at_max_recall``.
    """
    dets = [(fi, k, d[score_key]) for fi, ds in enumerate(fused) for k, d in enumerate(ds)]
    dets.sort(key=lambda t: (-t[2], t[0], t[1]))
    gt_ok = [fr.gt_valid[:, HEAD] & fr.gt_valid[:, NECK] for fr in frames]
    num_gt = int(sum(g.sum() for g in gt_ok))
    used = [np.zeros(len(g), bool) for g in gt_ok]
    tp = np.zeros(len(dets), bool)
    for r, (fi, k, _) in enumerate(dets):
        fr, d = frames[fi], fused[fi][k]
        if len(used[fi]) == 0 or not (d["valid"][HEAD] and d["valid"][NECK]):
            continue  # a detection without head or neck can only be a false positive
        dh = np.linalg.norm(fr.gt_room[:, HEAD] - d["joints"][HEAD], axis=1)
        dn = np.linalg.norm(fr.gt_room[:, NECK] - d["joints"][NECK], axis=1)
        ok = gt_ok[fi] & ~used[fi] & (dh < tp_mm) & (dn < tp_mm)
        if np.any(ok):
            cand = np.flatnonzero(ok)
            m = cand[np.argmin(np.maximum(dh, dn)[cand])]
            used[fi][m] = True
            tp[r] = True
    ctp = np.cumsum(tp)
    precision = ctp / np.arange(1, len(dets) + 1) if len(dets) else np.zeros(0)
    recall = ctp / max(num_gt, 1) if len(dets) else np.zeros(0)
    return {
        "precision": precision.tolist(),
        "recall": recall.tolist(),
        "ap": average_precision(precision, recall),
        "num_gt": num_gt,
        "num_det": len(dets),
        "num_tp": int(tp.sum()),
        "max_recall": float(recall[-1]) if len(recall) else 0.0,
        "precision_at_max_recall": float(precision[-1]) if len(precision) else 0.0,
    }


def average_precision(precision, recall) -> float:
    """Area under the PR curve, VOC all-point interpolation (precision made monotone)."""
    recall = np.asarray(recall, np.float64)
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    r = np.concatenate([[0.0], recall, recall[-1:] if len(recall) else [0.0]])
    for i in range(len(p) - 2, -1, -1):
        p[i] = max(p[i], p[i + 1])
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


def precision_at_recall(pr: dict, recall: float) -> float:
    """Highest precision reached at recall >= ``recall`` (NaN if never reached)."""
    p, r = np.asarray(pr["precision"]), np.asarray(pr["recall"])
    ok = r >= recall
    return float(p[ok].max()) if np.any(ok) else float("nan")


def figure4b(
    frames,
    table: SkeletonTable,
    forest_cfg,
    *,
    n_layers: int,
    test_layer: int,
    threshold: float,
    threshold_mm: float,
    tp_mm: float,
) -> dict:
    """3D detection PR after fusion with and without the prior (see module docstring)."""
    prob = prior_probabilities(table, forest_cfg, n_layers=n_layers, test_layer=test_layer)
    lookup = {
        (int(f), int(v), int(i)): p
        for f, v, i, p in zip(table.frame, table.view, table.index, prob)
    }
    keep_all = lambda fi, v, i: True
    keep_prior = lambda fi, v, i: lookup[(fi, v, i)] >= threshold
    get_prob = lambda fi, v, i: lookup[(fi, v, i)]
    fused_none = fuse_frames(frames, keep_all, threshold_mm=threshold_mm, prob=get_prob)
    fused_prior = fuse_frames(frames, keep_prior, threshold_mm=threshold_mm, prob=get_prob)
    curves = {
        "no_prior": detection_pr(frames, fused_none, tp_mm=tp_mm),
        "prior": detection_pr(frames, fused_prior, tp_mm=tp_mm),
        "prior_ranked_by_probability": detection_pr(
            frames, fused_prior, tp_mm=tp_mm, score_key="prob_score"
        ),
    }
    kept = prob >= threshold
    support = {
        name: np.bincount([d["num_support"] for ds in f for d in ds], minlength=4).tolist()
        for name, f in (("no_prior", fused_none), ("prior", fused_prior))
    }
    return {
        "curves": curves,
        "prior": {
            "threshold": threshold,
            "n_layers": n_layers,
            "test_layer": test_layer,
            "kept_fraction": float(kept.mean()),
            "accuracy": float(np.mean(kept == table.labels)),
            "kept_positive_recall": float(kept[table.labels].mean())
            if table.labels.any()
            else float("nan"),
            "rejected_negative_rate": float((~kept[~table.labels]).mean())
            if (~table.labels).any()
            else float("nan"),
        },
        "support_histogram": support,
        "fused": {"no_prior": fused_none, "prior": fused_prior},
    }
