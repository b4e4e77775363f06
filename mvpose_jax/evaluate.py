"""Evaluation protocols: MVOR's 2D PCK, 3D part error by supporting views, 3D detection AP.

Command line::

    python -m mvpose_jax.evaluate pck2d    --gt GT.json --dt DT.json [--thresh 0.2] [--json OUT]
    python -m mvpose_jax.evaluate errors3d --gt GT.json --pred PRED.json [--json OUT]
    python -m mvpose_jax.evaluate detect3d --gt GT.json --pred PRED.json [--json OUT]

Inputs:

* Ground truth: an MVOR annotation file (path), its parsed dict, or an
  :class:`~mvpose_jax.data.mvor.MVORDataset` (e.g. one day split). Every image / frame of the
  ground truth is evaluated; people without detections count as missed.
* 2D detections: a COCO-style results list of ``{"image_id", "score", "keypoints"}`` with
  ``keypoints`` = 10 x (x, y, v) in MVOR joint order, and / or ``"coco_keypoints"`` = 17 x
  (x, y, v) in COCO order (converted as MVOR's evaluation does). MVOR's published result files
  (``detections_results/*_kps*.json``) carry both keys, ``keypoints`` sometimes as an empty
  list; as in MVOR's ``eval_pck_2dpose.py``, ``coco_keypoints`` is read whenever it is there
  and not empty, else ``keypoints``. A joint at (0, 0) is absent (MVOR's convention; ``v`` is
  not read). ``category_id`` is not read (every entry is a person). Only the order of the
  scores matters: any scale (MVOR's files have scores in [0, 1] and in the hundreds).
* 3D predictions: a list of ``{"image_ids": multi-view id, "keypoints3D", "score",
  "support"}`` in millimetres in camera 1's frame (the frame of MVOR's 3D ground truth);
  ``support`` = number of views supporting the skeleton. ``keypoints3D`` takes one of the
  layouts of :func:`parse_keypoints3d`: 10 x (X, Y, Z) as 30 numbers or ten triples, 10 x
  (X, Y, Z, v) as 40 numbers or ten 4-lists, or MVOR's annotation layout 12 x (X, Y, Z, v)
  as 48 numbers or twelve 4-lists (the two extra points ignored). A joint given as null /
  NaN, as (0, 0, 0), or with v <= 0 is missing.

Protocols:

* **pck2d** (MVOR's ``eval_pck_2dpose.py``): every ground-truth person with keypoints
  (``only_bbox`` = 0 and at least one annotated joint) is matched to the highest-scoring
  detection of its image whose keypoint box covers more than 0.3 of the person's keypoint box
  (intersection / ground-truth area, boxes of the present keypoints with MVOR's +1 pixel
  convention); a detection may serve several people. A joint is correct when both the
  ground truth and the detection have it and their distance is at most ``thresh * (max side
  + 1)`` of the ground-truth keypoint box. Unmatched people and unannotated joints count as
  wrong. Left/right joints are averaged; the Head column averages head and neck; the mean is
  over the five columns. Ties in score go to the detection listed first in the file (MVOR's
  script picks the first detection of the image with that score even when it does not
  overlap; this one only picks among overlapping detections).
* **errors3d** (the paper's Table 2): per frame, predictions are matched one-to-one to
  ground truth greedily by increasing mean of the head and neck distances; a pair is
  eligible only when both distances are at most 300 mm (so a prediction whose head and neck
  are not both within 30 cm of a ground-truth skeleton stays unmatched). Ties go to the
  higher score, then to file order. Per part: Euclidean error in cm, mean ± std over the
  matched skeletons' joints that both sides have, pooling the left and right joints of a
  part; ``avg`` pools all parts but head and neck. Grouped by ``support`` (1, 2, 3, ...)
  with the share of matched skeletons in each group. Also the MVOR MPJPE variant
  (``eval_mpjp_error_3dpose.m``): per group, Shoulder / Elbow / Wrist = mean of the left and
  right joints' mean errors, Hip = error of the hip centre (mid-point of both hips), Average
  = mean of those four.
* **detect3d**: predictions of all frames sorted by decreasing score (stable); each is a
  true positive when its head and neck are both within 300 mm of a not-yet-matched
  ground-truth skeleton of its frame (the closest such one by mean head/neck distance is
  taken), else a false positive. Precision-recall over that ranking; AP is the area under
  the monotone precision envelope (all-point interpolation, PASCAL VOC 2010+). Ground-truth
  skeletons lacking a head or a neck cannot be matched by this rule and are left out of the
  recall denominator (reported as ``num_gt_ignored``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mvpose_jax.data.mvor import MVOR_NUM_POINTS3D, MVORDataset, load_mvor
from mvpose_jax.data.types import Person2D
from mvpose_jax.skeleton import (
    ERROR3D_GROUPS,
    HEAD,
    JOINT_NAMES,
    LHIP,
    LR_PAIRS,
    NECK,
    NUM_JOINTS,
    PCK_GROUPS,
    RHIP,
    coco17_to_mvor10,
)

__all__ = [
    "best_operating_point",
    "box_coverage",
    "coco17_to_mvor10_eval",
    "detect2d",
    "detect3d",
    "detections_from_arrays",
    "errors3d",
    "keypoint_box",
    "match_detection",
    "match_frame3d",
    "parse_keypoints3d",
    "pck2d",
    "pck_per_joint",
    "predictions3d_from_arrays",
]

PCK_COLUMNS = ("Head", "Shou", "Hip", "Elbo", "Wris")
ERROR_PARTS = ("Head", "Neck", "Shld", "Hip", "Elbow", "Wrist")
MVOR_PARTS = ("Shoulder", "Hip", "Elbow", "Wrist")
MAX_DIST_MM = 300.0


def _as_dataset(gt) -> MVORDataset:
    if isinstance(gt, MVORDataset):
        return gt
    if isinstance(gt, dict):
        return MVORDataset(gt)
    if isinstance(gt, (str, os.PathLike)):
        return load_mvor(gt)
    raise ValueError(
        f"ground truth must be an MVOR json path, dict or MVORDataset, got {type(gt).__name__}"
    )


def _as_list(items, what: str) -> tuple[list, str]:
    if isinstance(items, (str, os.PathLike)):
        path = Path(items)
        if not path.is_file():
            raise FileNotFoundError(f"{what} file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
        source = str(path)
    else:
        data, source = items, f"<{what}>"
    if not isinstance(data, list):
        raise ValueError(
            f"{source}: {what} must be a JSON list of objects, got {type(data).__name__}"
        )
    return data, source


def _score(e: dict, where: str) -> float:
    if "score" not in e:
        raise ValueError(f"{where}: missing key 'score'")
    s = e["score"]
    s = s[0] if isinstance(s, list) and len(s) == 1 else s
    try:
        s = float(s)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: score {e['score']!r} is not a number") from None
    if not math.isfinite(s):
        raise ValueError(f"{where}: score {s} is not finite")
    return s


# ============================================================================= 2D PCK


def coco17_to_mvor10_eval(coco: np.ndarray) -> np.ndarray:
    """COCO-17 (x, y) → MVOR-10 (x, y) exactly as MVOR's PCK script converts detections.

    Head: mid-point of both eyes, else of both ears, else the nose, else the right eye, the
    left eye, the right ear, the left ear. Neck: mid-point of the shoulders, else the right
    shoulder, else the left one. Other joints map directly.

    Args:
      coco: (17, 2) with NaN for absent points.

    Returns:
      (10, 2) with NaN where the joint cannot be formed.
    """
    coco = np.asarray(coco, np.float64)
    if coco.shape != (17, 2):
        raise ValueError(f"coco17_to_mvor10_eval: expected (17, 2), got {coco.shape}")
    ok = ~np.isnan(coco).any(1)
    mvor = coco17_to_mvor10(np.concatenate([np.nan_to_num(coco), ok[:, None] * 1.0], 1))
    return np.where(mvor[:, 2:] > 0, mvor[:, :2], np.nan)


def keypoint_box(points: np.ndarray) -> np.ndarray | None:
    """[x1, y1, x2, y2] of the present (non-NaN) points (K, 2), or None if there are none."""
    points = np.asarray(points, np.float64)
    ok = ~np.isnan(points).any(-1)
    if not ok.any():
        return None
    p = points[ok]
    return np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])


def box_coverage(det_boxes: np.ndarray, gt_box: np.ndarray) -> np.ndarray:
    """Intersection of each detection box with the ground-truth box over the latter's area.

    Boxes are [x1, y1, x2, y2] in pixels, inclusive (MVOR's +1 convention: a box spanning
    x1..x2 is ``x2 - x1 + 1`` wide).

    Args:
      det_boxes: (D, 4).
      gt_box: (4,).

    Returns:
      (D,) coverage in [0, 1].
    """
    d = np.asarray(det_boxes, np.float64).reshape(-1, 4)
    g = np.asarray(gt_box, np.float64)
    area = (g[2] - g[0] + 1) * (g[3] - g[1] + 1)
    w = np.clip(np.minimum(g[2], d[:, 2]) - np.maximum(g[0], d[:, 0]) + 1, 0, None)
    h = np.clip(np.minimum(g[3], d[:, 3]) - np.maximum(g[1], d[:, 1]) + 1, 0, None)
    return w * h / area


def match_detection(
    gt_box: np.ndarray, det_boxes: np.ndarray, scores: np.ndarray, overlap: float = 0.3
) -> int:
    """Index of the best detection for one ground-truth person, or -1.

    The highest-scoring detection whose box covers more than ``overlap`` of ``gt_box``
    (:func:`box_coverage`); among equal scores the first one. Detections without a box
    (NaN rows) never match.
    """
    det_boxes = np.asarray(det_boxes, np.float64).reshape(-1, 4)
    if det_boxes.shape[0] == 0:
        return -1
    cov = box_coverage(np.nan_to_num(det_boxes, nan=-1e9), gt_box)
    cand = np.flatnonzero((cov > overlap) & ~np.isnan(det_boxes).any(1))
    if cand.size == 0:
        return -1
    s = np.asarray(scores, np.float64)[cand]
    return int(cand[np.argmax(s)])  # argmax: first of equal maxima


def pck_per_joint(pred_uv: np.ndarray, gt: np.ndarray, thresh: float = 0.2) -> np.ndarray:
    """Which predicted joints are correct for one ground-truth person (MVOR's PCK rule).

    Args:
      pred_uv: (J, 2) predicted pixels; NaN (or (0, 0)) where the prediction has no joint.
      gt: (J, 3) ground truth (u, v, visibility); a joint at (0, 0) is not annotated.
      thresh: fraction of the ground-truth size, ``max side + 1`` of the box of its
        annotated joints.

    Returns:
      (J,) bool: both present and distance <= ``thresh * size``. All False when the person
      has no annotated joint.
    """
    pred = np.asarray(pred_uv, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.ndim != 2 or pred.shape[1] != 2 or gt.shape != (pred.shape[0], 3):
        raise ValueError(
            f"pck_per_joint: expected pred_uv (J, 2) and gt (J, 3), got {pred.shape} and {gt.shape}"
        )
    if not thresh > 0:
        raise ValueError(f"pck_per_joint: thresh must be > 0, got {thresh}")
    gt_ok = ~((gt[:, 0] == 0) & (gt[:, 1] == 0))
    if not gt_ok.any():
        return np.zeros(pred.shape[0], bool)
    pred_ok = ~np.isnan(pred).any(1) & ~((pred[:, 0] == 0) & (pred[:, 1] == 0))
    g = gt[gt_ok, :2]
    size = np.max(g.max(0) - g.min(0) + 1)
    dist = np.linalg.norm(np.where(pred_ok[:, None], pred, 0.0) - gt[:, :2], axis=1)
    return gt_ok & pred_ok & (dist <= thresh * size)


def _keypoint_list(e: dict, key: str, n: int, where: str) -> np.ndarray | None:
    """``e[key]`` as (n, 3) floats; None when the key is absent or holds an empty list."""
    if key not in e:
        return None
    raw = e[key]
    if not isinstance(raw, (list, tuple, np.ndarray)):
        raise ValueError(
            f"{where}: '{key}' must be a list of {3 * n} numbers ({n} x (x, y, v)), "
            f"got {type(raw).__name__}"
        )
    if len(raw) == 0:
        return None
    try:
        kp = np.asarray(raw, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: '{key}' is not a list of numbers") from None
    if kp.size != 3 * n:
        raise ValueError(
            f"{where}: '{key}' must have {3 * n} values ({n} x (x, y, v)), got {kp.size}"
        )
    return kp.reshape(n, 3)


def _parse_detection(e: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(joints10 (10, 2) NaN = absent, box points (K, 2)) of one detection entry.

    ``coco_keypoints`` wins over ``keypoints`` when both hold values (MVOR's published
    result files carry both and MVOR's script reads the COCO ones); an empty list counts as
    absent. Both keys are checked for their length when present.
    """
    if not isinstance(e, dict):
        raise ValueError(f"{where}: expected an object, got {type(e).__name__}")
    kp10 = _keypoint_list(e, "keypoints", NUM_JOINTS, where)
    kp17 = _keypoint_list(e, "coco_keypoints", 17, where)
    if kp17 is not None:
        key, kp = "coco_keypoints", kp17
    elif kp10 is not None:
        key, kp = "keypoints", kp10
    else:
        raise ValueError(
            f"{where}: no keypoints: give 'keypoints' (10 x (x, y, v), MVOR order) or "
            f"'coco_keypoints' (17 x (x, y, v)); both are missing or empty"
        )
    xy = kp[:, :2].copy()
    xy[(xy[:, 0] == 0) & (xy[:, 1] == 0)] = np.nan
    if not np.all(np.isfinite(xy) | np.isnan(xy)):
        raise ValueError(f"{where}: '{key}' has infinite coordinates")
    joints = xy if kp is kp10 else coco17_to_mvor10_eval(xy)
    return joints, xy


def _pck_columns(per_joint: np.ndarray) -> dict[str, float]:
    """Per-joint rates (10,) → MVOR's five columns (left/right and head/neck averaged)."""
    return {name: float(np.mean(per_joint[list(PCK_GROUPS[name])])) for name in PCK_COLUMNS}


def pck2d(
    gt, detections, thresh: float = 0.2, *, overlap: float = 0.3, return_rows: bool = False
) -> dict:
    """MVOR's 2D PCK of detections against the ground truth (see the module docstring).

    Args:
      gt: MVOR annotation path, dict or :class:`MVORDataset`.
      detections: path of a JSON results list, or the list itself.
      thresh: PCK threshold as a fraction of the person size.
      overlap: box coverage a detection needs to be matched to a person.
      return_rows: also return ``rows``: per ground-truth person its ``image_ids`` and
        ``correct`` (P, J) joints, e.g. for bootstrap intervals over images.

    Returns:
      dict with the five columns ``Head Shou Hip Elbo Wris`` and ``mean`` in percent,
      ``per_joint`` (percent by joint name), ``num_persons``, ``num_matched``,
      ``num_detections``, ``thresh``.

    Raises:
      ValueError: for a detection of an image the ground truth does not have, a malformed
        entry (naming its index and key), or a ground truth without annotated people.
    """
    ds = _as_dataset(gt)
    dets, source = _as_list(detections, "detections")
    if not thresh > 0:
        raise ValueError(f"pck2d: thresh must be > 0, got {thresh}")
    per_image: dict[int, list[tuple[np.ndarray, np.ndarray, float]]] = {}
    for i, e in enumerate(dets):
        where = f"{source}[{i}]"
        if not isinstance(e, dict) or "image_id" not in e:
            raise ValueError(f"{where}: missing key 'image_id'")
        try:
            iid = int(e["image_id"])
        except (TypeError, ValueError):
            raise ValueError(f"{where}: image_id {e['image_id']!r} is not an integer") from None
        if iid not in ds.images:
            raise ValueError(
                f"{where}: image_id {iid} is not an image of the ground truth {ds.source}"
            )
        joints, box_pts = _parse_detection(e, where)
        per_image.setdefault(iid, []).append((joints, box_pts, _score(e, where)))
    rows, row_images, matched = [], [], 0
    for iid in ds.images:
        cand = per_image.get(iid, [])
        boxes = np.array(
            [
                keypoint_box(b) if keypoint_box(b) is not None else np.full(4, np.nan)
                for _, b, _ in cand
            ]
        ).reshape(-1, 4)
        scores = np.array([s for _, _, s in cand])
        for person in ds.persons2d(iid):
            if person.only_bbox or not person.valid.any():
                continue
            k = match_detection(_gt_box(person), boxes, scores, overlap)
            row_images.append(iid)
            if k < 0:
                rows.append(np.zeros(NUM_JOINTS, bool))
            else:
                matched += 1
                rows.append(pck_per_joint(cand[k][0], person.keypoints, thresh))
    if not rows:
        raise ValueError(f"pck2d: the ground truth {ds.source} has no person with keypoints")
    per_joint = np.mean(rows, axis=0)
    cols = _pck_columns(per_joint)
    out = {name: 100 * v for name, v in cols.items()}
    out["mean"] = float(np.mean(list(out.values())))
    out["per_joint"] = {n: float(100 * v) for n, v in zip(JOINT_NAMES, per_joint)}
    out.update(
        num_persons=len(rows), num_matched=matched, num_detections=len(dets), thresh=float(thresh)
    )
    if return_rows:
        out["rows"] = {"image_ids": np.asarray(row_images, np.int64), "correct": np.stack(rows)}
    return out


def detect2d(
    gt, detections, thresh: float = 0.2, *, overlap: float = 0.3, min_correct: float = 0.5
) -> dict:
    """Precision-recall of 2D person detection, with PCK-correct joints deciding a match.

    Detections of all images are ranked by decreasing score (stable). Each is a true
    positive when its keypoint box covers more than ``overlap`` of a not-yet-matched
    ground-truth person's box and at least ``min_correct`` of that person's annotated joints
    are correct by MVOR's PCK rule (:func:`pck_per_joint`); of several such people the one
    with the most correct joints is taken. Every person with keypoints counts in the recall.

    Returns:
      dict with ``precision``, ``recall``, ``scores`` (the ranked detections' scores),
      ``f1``, ``ap`` (:func:`average_precision`), ``num_gt``, ``num_predictions``.
    """
    ds = _as_dataset(gt)
    dets, source = _as_list(detections, "detections")
    parsed = []
    for i, e in enumerate(dets):
        where = f"{source}[{i}]"
        if not isinstance(e, dict) or "image_id" not in e:
            raise ValueError(f"{where}: missing key 'image_id'")
        iid = int(e["image_id"])
        if iid not in ds.images:
            raise ValueError(
                f"{where}: image_id {iid} is not an image of the ground truth {ds.source}"
            )
        joints, box_pts = _parse_detection(e, where)
        parsed.append((iid, joints, keypoint_box(box_pts), _score(e, where)))
    people: dict[int, list[Person2D]] = {
        iid: [p for p in ds.persons2d(iid) if not p.only_bbox and p.valid.any()]
        for iid in ds.images
    }
    num_gt = sum(len(v) for v in people.values())
    used = {iid: np.zeros(len(v), bool) for iid, v in people.items()}
    order = sorted(range(len(parsed)), key=lambda i: -parsed[i][3])
    tp = np.zeros(len(order), bool)
    for rank, i in enumerate(order):
        iid, joints, box, _ = parsed[i]
        if box is None:
            continue
        best, best_n = -1, -1
        for k, person in enumerate(people[iid]):
            if used[iid][k] or box_coverage(box[None], _gt_box(person))[0] <= overlap:
                continue
            correct = pck_per_joint(joints, person.keypoints, thresh)
            n_ann = int(person.valid.sum())
            n = int(correct.sum())
            if n >= min_correct * n_ann and n > best_n:
                best, best_n = k, n
        if best >= 0:
            used[iid][best] = True
            tp[rank] = True
    ctp = np.cumsum(tp)
    recall = ctp / max(num_gt, 1)
    precision = ctp / np.arange(1, len(order) + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(ctp > 0, 2 * precision * recall / (precision + recall), 0.0)
    return {
        "precision": precision,
        "recall": recall,
        "scores": np.array([parsed[i][3] for i in order]),
        "f1": f1,
        "ap": average_precision(recall, precision) if len(order) else 0.0,
        "num_gt": num_gt,
        "num_predictions": len(order),
    }


def _gt_box(person: Person2D) -> np.ndarray:
    return keypoint_box(np.where(person.valid[:, None], person.keypoints[:, :2], np.nan))


def format_pck(result: dict) -> str:
    """MVOR's two-line PCK print: ``[Head Shou  Hip Elbo Wris] [ mean ]``."""
    vals = " ".join(f"{result[c]:4.1f}" for c in PCK_COLUMNS)
    return (
        f"  PCK results (thresh {result['thresh']:g}, {result['num_persons']} persons, "
        f"{result['num_matched']} matched)\n"
        f"[Head Shou  Hip Elbo Wris] [ mean ]\n[{vals}] [ {result['mean']:.1f} ]"
    )


def detections_from_arrays(
    image_id: int, uv: np.ndarray, valid: np.ndarray, scores: np.ndarray
) -> list[dict]:
    """2D detections of one image in the results format (MVOR joint order).

    Args:
      image_id: the MVOR image id.
      uv: (P, 10, 2) pixels.
      valid: (P, 10) bool; invalid joints are written as (0, 0, 0).
      scores: (P,).
    """
    uv, valid, scores = np.asarray(uv, np.float64), np.asarray(valid, bool), np.asarray(scores)
    if (
        uv.ndim != 3
        or uv.shape[1:] != (NUM_JOINTS, 2)
        or valid.shape != uv.shape[:2]
        or scores.shape != uv.shape[:1]
    ):
        raise ValueError(
            f"detections_from_arrays: expected uv (P, 10, 2), valid (P, 10), "
            f"scores (P,), got {uv.shape}, {valid.shape}, {scores.shape}"
        )
    out = []
    for p in range(uv.shape[0]):
        kp = np.zeros((NUM_JOINTS, 3))
        kp[valid[p], :2] = uv[p][valid[p]]
        kp[valid[p], 2] = 1
        out.append(
            {
                "image_id": int(image_id),
                "score": float(scores[p]),
                "keypoints": kp.reshape(-1).tolist(),
            }
        )
    return out


# ============================================================================= 3D


def predictions3d_from_arrays(
    frame_id: str, joints: np.ndarray, valid: np.ndarray, scores: np.ndarray, support: np.ndarray
) -> list[dict]:
    """3D predictions of one frame in the results format.

    Args:
      frame_id: the multi-view id.
      joints: (N, 10, 3) mm in camera 1's frame (use ``geometry.world_to_ref`` from the
        room frame).
      valid: (N, 10) bool; invalid joints are written as null.
      scores: (N,).
      support: (N,) number of supporting views.
    """
    joints, valid = np.asarray(joints, np.float64), np.asarray(valid, bool)
    scores, support = np.asarray(scores), np.asarray(support)
    n = joints.shape[0] if joints.ndim == 3 else -1
    if (
        joints.shape[1:] != (NUM_JOINTS, 3)
        or valid.shape != (n, NUM_JOINTS)
        or scores.shape != (n,)
        or support.shape != (n,)
    ):
        raise ValueError(
            f"predictions3d_from_arrays: expected joints (N, 10, 3), valid (N, 10), "
            f"scores (N,), support (N,), got {joints.shape}, {valid.shape}, "
            f"{scores.shape}, {support.shape}"
        )
    out = []
    for i in range(n):
        flat = [
            None if not valid[i, j] else float(c) for j in range(NUM_JOINTS) for c in joints[i, j]
        ]
        out.append(
            {
                "image_ids": str(frame_id),
                "keypoints3D": flat,
                "score": float(scores[i]),
                "support": int(support[i]),
            }
        )
    return out


#: the accepted ``keypoints3D`` layouts: (points, values per point) → description.
_LAYOUTS3D = {
    (NUM_JOINTS, 3): "10 x (X, Y, Z)",
    (NUM_JOINTS, 4): "10 x (X, Y, Z, v)",
    (MVOR_NUM_POINTS3D, 4): f"MVOR's {MVOR_NUM_POINTS3D} x (X, Y, Z, v)",
}
_LAYOUTS3D_TEXT = (
    "10 x (X, Y, Z) as 30 numbers or ten [X, Y, Z] lists, 10 x (X, Y, Z, v) as 40 numbers "
    "or ten [X, Y, Z, v] lists, or MVOR's annotation layout 12 x (X, Y, Z, v) as 48 numbers "
    "or twelve [X, Y, Z, v] lists"
)


def _number(c, where: str) -> float:
    if c is None:
        return np.nan
    if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: {c!r} is not a number")
    return float(c)


def parse_keypoints3d(raw, where: str = "keypoints3D") -> np.ndarray:
    """The 10 joints of one 3D skeleton from any of the accepted ``keypoints3D`` layouts.

    Layouts (the shape decides; nothing else is guessed):

    * 30 numbers or ten ``[X, Y, Z]`` lists: 10 x (X, Y, Z) in MVOR joint order;
    * 40 numbers or ten ``[X, Y, Z, v]`` lists: 10 x (X, Y, Z, v), ``v`` the visibility;
    * 48 numbers or twelve ``[X, Y, Z, v]`` lists: MVOR's annotation layout (12 points, only
      the first 10 are joints; the two extra points are ignored, as MVOR's tools do).

    A coordinate given as null (None) or NaN, a joint at (0, 0, 0), a joint given as null in
    a list-of-lists layout, and a joint with ``v`` <= 0 or null are missing.

    Args:
      raw: the ``keypoints3D`` value (a JSON list, or a NumPy array of one of those shapes).
      where: text naming the entry in error messages.

    Returns:
      (10, 3) float64 millimetres, NaN rows for missing joints.

    Raises:
      ValueError: naming ``where`` and the shape for any other shape (a list mixing numbers
        and lists, lists of different lengths, 36 numbers, ...), a non-number or an
        infinite value.
    """
    if isinstance(raw, np.ndarray):
        raw = raw.tolist()
    if not isinstance(raw, (list, tuple)):
        raise ValueError(f"{where}: expected a list ({_LAYOUTS3D_TEXT}), got {type(raw).__name__}")
    nested = [isinstance(c, (list, tuple)) for c in raw]
    if any(nested) and not all(n or c is None for n, c in zip(nested, raw)):
        raise ValueError(
            f"{where}: mixes numbers and lists ({len(raw)} entries); expected {_LAYOUTS3D_TEXT}"
        )
    if any(nested):
        widths = sorted({len(c) for c in raw if c is not None})
        if len(widths) != 1 or (len(raw), widths[0]) not in _LAYOUTS3D:
            shape = (
                f"({len(raw)}, {widths[0]})"
                if len(widths) == 1
                else (f"{len(raw)} lists of lengths {widths}")
            )
            raise ValueError(
                f"{where}: shape {shape} is not an accepted layout; expected {_LAYOUTS3D_TEXT}"
            )
        width = widths[0]
        rows = [[None] * width if c is None else list(c) for c in raw]
    else:
        width = {3 * NUM_JOINTS: 3, 4 * NUM_JOINTS: 4, 4 * MVOR_NUM_POINTS3D: 4}.get(len(raw))
        if width is None:
            raise ValueError(
                f"{where}: {len(raw)} numbers is not an accepted layout; expected {_LAYOUTS3D_TEXT}"
            )
        rows = [list(raw[i : i + width]) for i in range(0, len(raw), width)]
    pts = np.array(
        [[_number(c, f"{where}[point {k}]") for c in row] for k, row in enumerate(rows)]
    )[:NUM_JOINTS]
    if np.isinf(pts).any():
        raise ValueError(f"{where}: infinite coordinates")
    joints = pts[:, :3].copy()
    missing = np.isnan(joints).any(1) | np.all(joints == 0, axis=1)
    if width == 4:
        missing |= ~(pts[:, 3] > 0)  # v <= 0 or NaN
    joints[missing] = np.nan
    return joints


class _Pred3D:
    __slots__ = ("frame_id", "joints", "valid", "score", "support", "index")

    def __init__(self, frame_id, joints, valid, score, support, index):
        self.frame_id, self.joints, self.valid = frame_id, joints, valid
        self.score, self.support, self.index = score, support, index


def _parse_predictions3d(ds: MVORDataset, predictions, need_support: bool) -> list[_Pred3D]:
    preds, source = _as_list(predictions, "predictions")
    out = []
    frames = set(ds.frame_ids)
    for i, e in enumerate(preds):
        where = f"{source}[{i}]"
        if not isinstance(e, dict):
            raise ValueError(f"{where}: expected an object, got {type(e).__name__}")
        for key in ("image_ids", "keypoints3D"):
            if key not in e:
                raise ValueError(f"{where}: missing key '{key}'")
        fid = str(e["image_ids"])
        if fid not in frames:
            raise ValueError(
                f"{where}: image_ids {fid!r} is not a frame of the ground truth {ds.source}"
            )
        kp = parse_keypoints3d(e["keypoints3D"], f"{where}: 'keypoints3D'")
        valid = ~np.isnan(kp).any(1) & ~np.all(kp == 0, axis=1)
        support = 0
        if need_support or "support" in e:
            if "support" not in e:
                raise ValueError(f"{where}: missing key 'support' (number of supporting views)")
            try:
                support = int(e["support"])
            except (TypeError, ValueError):
                raise ValueError(f"{where}: support {e['support']!r} is not an integer") from None
            if support < 1 and need_support:
                raise ValueError(f"{where}: support must be >= 1, got {support}")
        out.append(_Pred3D(fid, np.nan_to_num(kp), valid, _score(e, where), support, i))
    return out


def _head_neck_distances(pred_joints, pred_valid, gt_joints, gt_valid) -> np.ndarray:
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
    d = _head_neck_distances(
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


def _gt3d(ds: MVORDataset, fid: str) -> tuple[np.ndarray, np.ndarray]:
    people = ds.persons3d(fid)
    if not people:
        return np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS), bool)
    return np.stack([p.keypoints for p in people]), np.stack([p.valid for p in people])


def _stats_cm(errors_mm: list[float]) -> dict:
    e = np.asarray(errors_mm, np.float64) / 10.0
    if e.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(e.mean()), "std": float(e.std()), "n": int(e.size)}


def errors3d(gt, predictions, *, max_dist_mm: float = MAX_DIST_MM) -> dict:
    """3D part localisation error by number of supporting views (the paper's Table 2).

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
    ds = _as_dataset(gt)
    preds = _parse_predictions3d(ds, predictions, need_support=True)
    by_frame: dict[str, list[_Pred3D]] = {}
    for p in preds:
        by_frame.setdefault(p.frame_id, []).append(p)
    # per matched skeleton: support, per-joint error (10,) NaN where unavailable, hip centre
    records: list[tuple[int, np.ndarray, float]] = []
    num_gt = 0
    for fid in ds.frame_ids:
        gj, gv = _gt3d(ds, fid)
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

    def summarize(recs) -> dict:
        errs = np.array([r[1] for r in recs]).reshape(-1, NUM_JOINTS)
        hip_c = np.array([r[2] for r in recs])
        parts = {}
        for name in ERROR_PARTS:
            vals = errs[:, list(ERROR3D_GROUPS[name])].reshape(-1)
            parts[name] = _stats_cm(vals[~np.isnan(vals)].tolist())
        body = [j for name in ERROR_PARTS[2:] for j in ERROR3D_GROUPS[name]]
        vals = errs[:, body].reshape(-1)
        parts["avg"] = _stats_cm(vals[~np.isnan(vals)].tolist())

        def mean_cm(x):
            x = np.asarray(x, np.float64)
            x = x[~np.isnan(x)]
            return float(x.mean() / 10) if x.size else None

        mvor = {}
        for name, (l, r) in zip(
            ("Shoulder", "Elbow", "Wrist"), (LR_PAIRS[0], LR_PAIRS[2], LR_PAIRS[3])
        ):
            ml, mr = mean_cm(errs[:, l]), mean_cm(errs[:, r])
            mvor[name] = None if ml is None or mr is None else (ml + mr) / 2
        mvor["Hip"] = mean_cm(hip_c)
        have = [mvor[k] for k in MVOR_PARTS if mvor[k] is not None]
        mvor["Average"] = float(np.mean(have)) if len(have) == len(MVOR_PARTS) else None
        return {
            "count": len(recs),
            "parts": parts,
            "mvor": {k: mvor[k] for k in (*MVOR_PARTS, "Average")},
        }

    groups = {}
    for s in sorted({r[0] for r in records}):
        recs = [r for r in records if r[0] == s]
        g = summarize(recs)
        g["share"] = 100.0 * len(recs) / len(records)
        groups[str(s)] = g
    result = {
        "groups": groups,
        "all": summarize(records) | {"share": 100.0 if records else 0.0},
        "num_predictions": len(preds),
        "num_matched": len(records),
        "num_gt": num_gt,
        "num_unmatched_predictions": len(preds) - len(records),
        "num_missed_gt": num_gt - len(records),
        "max_dist_mm": float(max_dist_mm),
    }
    return result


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


def detect3d(gt, predictions, *, max_dist_mm: float = MAX_DIST_MM) -> dict:
    """3D person detection: precision-recall over scores and average precision.

    Args:
      gt: MVOR annotation path, dict or :class:`MVORDataset`.
      predictions: path of a JSON predictions list, or the list itself.
      max_dist_mm: head and neck distance a true positive needs.

    Returns:
      dict with ``ap`` (in [0, 1]), ``precision``, ``recall`` and ``scores`` (one entry per
      prediction in ranking order), ``tp`` flags, ``num_gt``, ``num_gt_ignored``,
      ``num_predictions``, ``num_tp``, ``max_recall``, ``max_dist_mm``.
    """
    ds = _as_dataset(gt)
    preds = _parse_predictions3d(ds, predictions, need_support=False)
    gts, num_gt, ignored = {}, 0, 0
    for fid in ds.frame_ids:
        gj, gv = _gt3d(ds, fid)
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
        d = _head_neck_distances(p.joints[None], p.valid[None], gj, gv)[0]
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


def best_operating_point(
    gt,
    detections: list[dict],
    *,
    limits: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8),
    thresh: float = 0.2,
    overlap: float = 0.3,
    min_correct: float = 0.5,
) -> dict:
    """The score threshold and per-image detection limit with the highest F1 of
    :func:`detect2d`.

    For every limit L the ``L`` best-scoring detections of each image are kept and the
    threshold that maximises F1 along the ranking is found; the (threshold, L) pair with the
    best F1 wins (ties: the smaller L). The threshold lies half-way between the scores of the
    last kept and the first dropped detection, so ``score > threshold`` reproduces the choice.

    Returns:
      dict with ``threshold``, ``max_per_image``, ``f1``, ``precision``, ``recall``,
      ``criterion`` and ``per_limit`` (the best F1 of each limit).
    """
    if not detections:
        raise ValueError("best_operating_point: no detections")
    by_image: dict[int, list[dict]] = {}
    for e in detections:
        by_image.setdefault(int(e["image_id"]), []).append(e)
    best, per_limit = None, {}
    for limit in sorted({int(x) for x in limits}):
        if limit < 1:
            raise ValueError(f"best_operating_point: limits must be >= 1, got {limit}")
        kept = [
            e
            for dets in by_image.values()
            for e in sorted(dets, key=lambda d: -float(d["score"]))[:limit]
        ]
        r = detect2d(gt, kept, thresh, overlap=overlap, min_correct=min_correct)
        i = int(np.argmax(r["f1"]))
        per_limit[limit] = float(r["f1"][i])
        if best is None or r["f1"][i] > best["f1"] + 1e-12:
            sc = r["scores"]
            t = (sc[i] + sc[i + 1]) / 2 if i + 1 < len(sc) else sc[i] - 1.0
            best = {
                "threshold": float(t),
                "max_per_image": limit,
                "f1": float(r["f1"][i]),
                "precision": float(r["precision"][i]),
                "recall": float(r["recall"][i]),
            }
    best["criterion"] = (
        f"max F1 of 2D person detection (a match: box coverage > {overlap}, at least "
        f"{min_correct:g} of the person's annotated joints PCK@{thresh}-correct)"
    )
    best["per_limit"] = per_limit
    return best


def average_precision(recall: Sequence[float], precision: Sequence[float]) -> float:
    """Area under the monotone precision envelope of a ranked PR curve (all points).

    Args:
      recall: (N,) non-decreasing recall after each ranked prediction.
      precision: (N,) precision after each ranked prediction.
    """
    r = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    steps = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[steps + 1] - r[steps]) * p[steps + 1]))


def format_detect3d(result: dict) -> str:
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


# ============================================================================= CLI


def _write_json(path: str | None, data: dict) -> None:
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(data, indent=1))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mvpose_jax.evaluate", description="MVOR evaluation protocols"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pck2d", help="MVOR 2D PCK of 2D detections")
    p.add_argument("--gt", required=True, help="MVOR annotation JSON")
    p.add_argument("--dt", required=True, help="COCO-style detection results JSON")
    p.add_argument("--thresh", type=float, default=0.2)
    p.add_argument("--json", default=None, help="write the numbers here")
    for name, text in (
        ("errors3d", "3D part error by supporting views (Table 2)"),
        ("detect3d", "3D detection precision-recall and AP"),
    ):
        p = sub.add_parser(name, help=text)
        p.add_argument("--gt", required=True, help="MVOR annotation JSON")
        p.add_argument("--pred", required=True, help="3D predictions JSON")
        p.add_argument(
            "--max-dist", type=float, default=MAX_DIST_MM, help="head/neck distance of a match, mm"
        )
        p.add_argument("--json", default=None, help="write the numbers here")
    args = parser.parse_args(argv)
    try:
        if args.command == "pck2d":
            res = pck2d(args.gt, args.dt, args.thresh)
            print(format_pck(res))
        elif args.command == "errors3d":
            res = errors3d(args.gt, args.pred, max_dist_mm=args.max_dist)
            print(format_errors3d(res))
        else:
            res = detect3d(args.gt, args.pred, max_dist_mm=args.max_dist)
            print(format_detect3d(res))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    _write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
