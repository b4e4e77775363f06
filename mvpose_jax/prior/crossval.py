"""Leave-one-day-out cross-validation of the prior.

The precision-recall of the fused detections it is judged by is
:func:`mvpose_jax.evaluate.detection3d.detection_pr`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvpose_jax.prior.features import skeleton_features
from mvpose_jax.prior.forest import AutoContextForest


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
