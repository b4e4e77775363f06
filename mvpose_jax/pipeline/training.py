"""Fitting the pipeline's data-dependent parts on training results: the prior, part lengths."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mvpose_jax.multiview.refine import mean_part_lengths
from mvpose_jax.prior import AutoContextForest, label_skeletons, skeleton_features
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["fit_prior", "gt_part_lengths", "prior_training_set"]


def gt_part_lengths(dataset) -> np.ndarray:
    """(9,) mean part lengths, mm, of a dataset's 3D ground truth (per ``TREE_EDGES`` edge)."""
    people = [p for fid in dataset.frame_ids for p in dataset.persons3d(fid)]
    if not people:
        raise ValueError(f"{dataset.source}: no 3D ground truth to measure part lengths on")
    return np.asarray(mean_part_lengths(people), np.float32)


def prior_training_set(records: Sequence[dict], dataset, *, thresh: float = 0.2):
    """Features, labels and frame groups of the single-view skeletons of some results.

    Args:
      records: pipeline results (``detections2d`` with ``keypoints3D_room``).
      dataset: the dataset holding their 2D ground truth.
      thresh: PCK threshold of the labels (fraction of the larger box side).

    Returns:
      (features (N, F), labels (N,) bool, groups (N,) int frame index).
    """
    feats, labels, groups = [], [], []
    for g, rec in enumerate(records):
        if "error" in rec or not rec["detections2d"]:
            continue
        by_image: dict[int, list[dict]] = {}
        for d in rec["detections2d"]:
            by_image.setdefault(int(d["image_id"]), []).append(d)
        for iid, dets in by_image.items():
            uv = np.array([np.reshape(d["keypoints"], (NUM_JOINTS, 3))[:, :2] for d in dets])
            persons = [
                p
                for p in dataset.persons2d(iid)
                if p.role == "clinician" and not p.only_bbox and np.any(p.keypoints[:, 2] > 0)
            ]
            gt_kp = np.array([p.keypoints for p in persons]).reshape(-1, NUM_JOINTS, 3)
            gt_box = np.array([p.bbox for p in persons]).reshape(-1, 4)
            lab = label_skeletons(uv, np.ones(uv.shape[:2], bool), gt_kp, gt_box, thresh=thresh)
            room = np.array([np.reshape(d["keypoints3D_room"], (NUM_JOINTS, 3)) for d in dets])
            valid = np.array([d["joint_valid"] for d in dets], bool)
            score = np.array([d["score"] for d in dets], np.float64)
            feats.append(skeleton_features(room, valid, score))
            labels.append(lab)
            groups.append(np.full(len(dets), g))
    if not feats:
        raise ValueError("prior_training_set: the training frames gave no single-view skeletons")
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(groups)


def fit_prior(records: Sequence[dict], dataset, forest_cfg, *, thresh: float = 0.2):
    """Fits the auto-context forest on the single-view skeletons of training results.

    Args:
      forest_cfg: ``n_layers``, ``test_layer``, ``n_estimators``, ``max_depth``, ``n_folds``,
        ``flip_augment``, ``seed`` (``configs/pipeline.py``'s ``prior.forest``).

    Returns:
      (the fitted :class:`mvpose_jax.prior.AutoContextForest`, a dict of training counts).
    """
    x, y, groups = prior_training_set(records, dataset, thresh=thresh)
    if y.all() or not y.any():
        raise ValueError(
            f"fit_prior: the {len(y)} training skeletons are all "
            f"{'positive' if y.all() else 'negative'}; the prior needs both"
        )
    forest = AutoContextForest(
        n_layers=int(forest_cfg.n_layers),
        n_estimators=int(forest_cfg.n_estimators),
        max_depth=int(forest_cfg.max_depth),
        seed=int(forest_cfg.seed),
        flip_augment=bool(forest_cfg.flip_augment),
        n_folds=int(min(forest_cfg.n_folds, max(2, len(np.unique(groups))))),
        test_layer=int(forest_cfg.test_layer) or None,
    )
    forest.fit(x, y, groups=groups)
    return forest, {
        "num_skeletons": int(len(y)),
        "positive_rate": float(y.mean()),
        "num_frames": int(len(np.unique(groups))),
    }
