"""What the MVOR 2D PCK protocol allows: detections built from the truth, as ceilings.

Two ceilings put a single-view result in proportion:

* :func:`truth_detections` — every annotated person's own keypoints as a detection. Under
  MVOR's matching (each person takes the highest-scoring detection whose box covers more
  than 0.3 of its box, :func:`~mvpose_jax.evaluate.pck.match_detection`) a person inside a
  neighbour's box can still be given the neighbour's skeleton, and unannotated joints
  always count as wrong, so even the truth scores below 100 %.
* :func:`best_candidate_detections` — the best skeleton a decoder restricted to a set of
  candidate locations per part could output: for every annotated joint the nearest
  candidate of its part when one lies within the PCK radius, otherwise a point just outside
  the radius (wrong, while the person's box stays the truth's). This is what any
  inference over those candidates (pictorial structures with any weights, any
  multi-person decoding) is bounded by, up to the order of the scores.

The detections' scores are a seeded random order: the protocol's outcome depends on it, and
no order is privileged without a model.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mvpose_jax.evaluate.pck import annotated_joints, person_size
from mvpose_jax.skeleton import NUM_JOINTS

__all__ = ["TRUTH_ORDERS", "best_candidate_detections", "truth_detections"]

#: a joint without a candidate in reach is placed this many PCK radii from the truth
OUTSIDE = 1.05


def _entry(image_id: int, uv: np.ndarray, score: float) -> dict:
    kp = np.concatenate([uv, np.ones((NUM_JOINTS, 1))], axis=1)
    return {
        "image_id": int(image_id),
        "category_id": 1,
        "score": float(score),
        "keypoints": [float(x) for x in kp.ravel()],
    }


def _check(kps: np.ndarray, where: str) -> np.ndarray:
    kps = np.asarray(kps, np.float64)
    if kps.ndim != 3 or kps.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"{where}: keypoints must be (P, {NUM_JOINTS}, 3), got {kps.shape}")
    return kps


#: score orders of :func:`truth_detections`: seeded random, or by the box of the annotated
#: joints, smaller people first or larger people first (how much the matching rides on it).
TRUTH_ORDERS = ("random", "small first", "large first")


def truth_detections(
    views: Iterable[tuple[int, np.ndarray]], seed: int = 0, order: str = "random"
) -> list[dict]:
    """Each annotated person of each view as a detection of itself.

    Args:
      views: (image id, keypoints (P, J, 3) as (u, v, visibility), (0, 0) = unannotated).
      seed: of the random score order.
      order: the score order (:data:`TRUTH_ORDERS`): "random", or by the area of the box
        of the person's annotated joints, "small first" (a smaller person's skeleton
        outscores a larger one's) or "large first".

    Returns:
      COCO-style results (one per person with at least one annotated joint).
    """
    if order not in TRUTH_ORDERS:
        raise ValueError(f"truth_detections: order must be one of {TRUTH_ORDERS}, got {order!r}")
    rng = np.random.default_rng(seed)
    out = []
    for image_id, kps in views:
        for kp in _check(kps, f"image {image_id}"):
            ok = annotated_joints(kp)
            if ok.any():
                if order == "random":
                    score = rng.random()
                else:
                    area = float(np.prod(np.ptp(kp[ok, :2], axis=0) + 1.0))
                    score = -area if order == "small first" else area
                out.append(_entry(image_id, np.where(ok[:, None], kp[:, :2], 0.0), score))
    return out


def best_candidate_detections(
    views: Iterable[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
    thresh: float = 0.2,
    seed: int = 0,
) -> list[dict]:
    """Per annotated person, the skeleton of the candidates nearest its joints.

    Args:
      views: (image id, keypoints (P, J, 3), candidate pixels (J, K, 2), candidate validity
        (J, K) bool) per view.
      thresh: the PCK radius as a fraction of the person's size (``max side + 1`` of the box
        of its annotated joints), as in :func:`~mvpose_jax.evaluate.pck.pck_per_joint`.
      seed: of the random score order.

    Returns:
      COCO-style results (one per person with at least one annotated joint).

    Raises:
      ValueError: for arrays of the wrong shape (naming the image).
    """
    rng = np.random.default_rng(seed)
    out = []
    for image_id, kps, cand_uv, cand_ok in views:
        kps = _check(kps, f"image {image_id}")
        cand_uv = np.asarray(cand_uv, np.float64)
        cand_ok = np.asarray(cand_ok, bool)
        if cand_uv.ndim != 3 or cand_uv.shape[0] != NUM_JOINTS or cand_uv.shape[2] != 2:
            raise ValueError(
                f"image {image_id}: candidate pixels must be ({NUM_JOINTS}, K, 2), "
                f"got {cand_uv.shape}"
            )
        if cand_ok.shape != cand_uv.shape[:2]:
            raise ValueError(
                f"image {image_id}: candidate validity {cand_ok.shape} does not match the "
                f"pixels {cand_uv.shape[:2]}"
            )
        j = np.arange(NUM_JOINTS)
        for kp in kps:
            ok = annotated_joints(kp)
            if not ok.any():
                continue
            radius = thresh * person_size(kp)
            dist = np.linalg.norm(cand_uv - kp[:, None, :2], axis=-1)
            dist = np.where(cand_ok, dist, np.inf)
            best = np.argmin(dist, axis=1)
            hit = ok & (dist[j, best] <= radius)
            miss = kp[:, :2] + np.array([OUTSIDE * radius, 0.0])
            uv = np.where(hit[:, None], cand_uv[j, best], np.where(ok[:, None], miss, 0.0))
            out.append(_entry(image_id, uv, rng.random()))
    return out
