"""Training labels of the prior: is a single-view skeleton a real, well-placed person?"""

from __future__ import annotations

import numpy as np

from mvpose_jax.skeleton import HEAD, LSHO, NECK, NUM_JOINTS, RSHO

#: the joints that must be correct for a positive label.
LABEL_JOINTS = (HEAD, NECK, LSHO, RSHO)


def label_skeletons(
    pred_uv,
    pred_valid,
    gt_keypoints,
    gt_bboxes,
    *,
    thresh: float = 0.2,
    side_agnostic: bool = True,
) -> np.ndarray:
    """Labels N detected skeletons of one view against the M ground-truth persons of it.

    Args:
      pred_uv: (N, J, 2) detected joint pixels (u, v).
      pred_valid: (N, J) bool, False for joints the detector did not place.
      gt_keypoints: (M, J, 3) ground truth (u, v, visibility); visibility 0 = unannotated.
      gt_bboxes: (M, 4) ground-truth boxes [x, y, w, h], pixels.
      thresh: PCK threshold as a fraction of the larger box side.
      side_agnostic: accept the two shoulders exchanged (see docs/prior_fusion.md).

    Returns:
      (N,) bool labels.
    """
    uv = np.asarray(pred_uv, np.float64)
    pv = np.asarray(pred_valid, bool)
    gt = np.asarray(gt_keypoints, np.float64).reshape(-1, NUM_JOINTS, 3)
    boxes = np.asarray(gt_bboxes, np.float64).reshape(-1, 4)
    if uv.ndim != 3 or uv.shape[1:] != (NUM_JOINTS, 2):
        raise ValueError(f"label_skeletons: pred_uv must be (N, {NUM_JOINTS}, 2), got {uv.shape}")
    if pv.shape != uv.shape[:2]:
        raise ValueError(f"label_skeletons: pred_valid must be {uv.shape[:2]}, got {pv.shape}")
    if boxes.shape[0] != gt.shape[0]:
        raise ValueError(
            f"label_skeletons: {gt.shape[0]} ground-truth persons but {boxes.shape[0]} boxes"
        )
    if not thresh > 0:
        raise ValueError(f"label_skeletons: thresh must be > 0, got {thresh}")
    if not np.all(np.isfinite(boxes)) or np.any(boxes[:, 2:] < 0):
        raise ValueError("label_skeletons: ground-truth boxes must be finite with w, h >= 0")
    n, m = uv.shape[0], gt.shape[0]
    if n == 0 or m == 0:
        return np.zeros(n, bool)
    bad = pv & ~np.all(np.isfinite(uv), -1)
    if np.any(bad):
        raise ValueError(f"label_skeletons: non-finite pixels on {int(bad.sum())} valid joints")
    radius = thresh * boxes[:, 2:].max(axis=1)  # (M,)
    gt_ok = gt[:, :, 2] > 0  # (M, J)

    # (N, M, J): joint j of detection n against joint j' of person m, for the identity and
    # the shoulder-swapped association.
    def correct(perm):
        d = np.linalg.norm(uv[:, None, :, :] - gt[None, :, perm, :2], axis=-1)
        return pv[:, None, :] & gt_ok[None, :, perm] & (d < radius[None, :, None])

    ident = np.arange(NUM_JOINTS)
    c = correct(ident)
    head_neck = c[:, :, HEAD] & c[:, :, NECK]
    shoulders = c[:, :, LSHO] & c[:, :, RSHO]
    if side_agnostic:
        swap = ident.copy()
        swap[[LSHO, RSHO]] = [RSHO, LSHO]
        cs = correct(swap)
        shoulders |= cs[:, :, LSHO] & cs[:, :, RSHO]
    return np.any(head_neck & shoulders, axis=1)
