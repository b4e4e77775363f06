"""Leave-one-day-out cross-validation of the prior, and precision-recall of 3D detections."""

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


def make_forest(
    cfg, *, flip: bool, n_layers: int, test_layer: int | None = None, seed_offset: int = 0
) -> AutoContextForest:
    """An unfitted forest of ``cfg`` (``n_estimators``, ``max_depth``, ``seed``, ``n_folds``,
    ``min_samples_leaf``, ``n_jobs``); fold ``k`` of a cross-validation uses
    ``seed_offset=k``."""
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


def cross_validation_days(table: SkeletonTable) -> list[int]:
    """The recording days of a table (the folds); raises ValueError for fewer than two."""
    days = sorted(int(d) for d in np.unique(table.day))
    if len(days) < 2:
        raise ValueError(f"cross-validation over days needs at least 2 days, got {days}")
    return days


def prior_probabilities(
    table: SkeletonTable, forest_cfg, *, n_layers: int, test_layer: int, flip: bool = True
) -> np.ndarray:
    """(N,) leave-one-day-out prior probabilities: each day scored by a forest of the others."""
    days = cross_validation_days(table)
    prob = np.full(len(table), np.nan)
    for k, day in enumerate(days):
        test = table.day == day
        train = table.subset(~test)
        forest = make_forest(
            forest_cfg, flip=flip, n_layers=n_layers, test_layer=test_layer, seed_offset=k
        )
        forest.fit(train.features, train.labels, groups=train.frame)
        prob[test] = forest.predict_proba(table.features[test])
    return prob


def detection_pr(frames, fused, *, tp_mm: float = 300.0, score_key: str = "score") -> dict:
    """Precision-recall of fused 3D detections.

    A detection is a true positive when its head and its neck are both within ``tp_mm`` of a
    not yet matched ground-truth person of its frame (greedy by descending score over the
    whole set, as in VOC/COCO detection); a detection without a head or neck position is a
    false positive; ground truth without a head or neck position cannot be matched and is
    not counted. AP is the area under the curve with VOC's all-point interpolation.

    Args:
      frames: the :class:`~mvpose_jax.prior.sources.FrameSkeletons` (their 3D ground truth).
      fused: per frame, a list of dicts with ``joints`` (J, 3) room mm, ``valid`` (J,) and
        the ranking score.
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
