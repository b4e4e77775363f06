"""Matching 3D skeletons to the ground truth by their head and neck distances."""

from __future__ import annotations

import numpy as np

from mvpose_jax.data.mvor import MVORDataset
from mvpose_jax.data.types import stack_persons3d
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS

__all__ = ["MAX_DIST_MM", "gt_skeletons", "head_neck_distances", "match_frame3d"]

#: head and neck distance a match needs, mm.
MAX_DIST_MM = 300.0


def gt_skeletons(ds: MVORDataset, fid: str) -> tuple[np.ndarray, np.ndarray]:
    """(joints (G, 10, 3) mm in camera 1's frame, valid (G, 10)) of a frame's 3D truth."""
    return stack_persons3d(ds.persons3d(fid))


def head_neck_distances(pred_joints, pred_valid, gt_joints, gt_valid) -> np.ndarray:
    """(P, G, 2) head and neck distances in mm; inf where either side lacks the joint."""
    d = np.full((len(pred_joints), len(gt_joints), 2), np.inf)
    for k, j in enumerate((HEAD, NECK)):
        ok = pred_valid[:, None, j] & gt_valid[None, :, j]
        dist = np.linalg.norm(pred_joints[:, None, j] - gt_joints[None, :, j], axis=-1)
        d[..., k] = np.where(ok, dist, np.inf)
    return d


def match_frame3d(
    pred_joints: np.ndarray,
    pred_valid: np.ndarray,
    pred_scores: np.ndarray,
    gt_joints: np.ndarray,
    gt_valid: np.ndarray,
    max_dist_mm: float = MAX_DIST_MM,
) -> list[tuple[int, int]]:
    """One-to-one matching of a frame's predictions to its ground truth (errors3d's rule).

    Greedy by increasing mean of head and neck distances over the pairs whose head and neck
    distances are both <= ``max_dist_mm``; ties go to the higher score, then the lower
    prediction index, then the lower ground-truth index.

    Args:
      pred_joints: (P, 10, 3) mm; pred_valid: (P, 10) bool; pred_scores: (P,).
      gt_joints: (G, 10, 3) mm; gt_valid: (G, 10) bool (same frame as the predictions).

    Returns:
      [(prediction index, ground-truth index)] in matching order.
    """
    pj = np.asarray(pred_joints, np.float64).reshape(-1, NUM_JOINTS, 3)
    gj = np.asarray(gt_joints, np.float64).reshape(-1, NUM_JOINTS, 3)
    if len(pj) == 0 or len(gj) == 0:
        return []
    d = head_neck_distances(
        pj,
        np.asarray(pred_valid, bool).reshape(-1, NUM_JOINTS),
        gj,
        np.asarray(gt_valid, bool).reshape(-1, NUM_JOINTS),
    )
    ok = np.all(d <= max_dist_mm, axis=-1)
    cost = d.mean(-1)
    scores = np.asarray(pred_scores, np.float64)
    pairs = sorted(((cost[p, g], -scores[p], p, g) for p, g in zip(*np.nonzero(ok))))
    used_p, used_g, out = set(), set(), []
    for _, _, p, g in pairs:
        if p not in used_p and g not in used_g:
            used_p.add(p)
            used_g.add(g)
            out.append((int(p), int(g)))
    return out
