"""MVOR's 2D PCK, and precision-recall of 2D person detection with PCK-correct matches."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mvpose_jax.data.mvor import MVORDataset
from mvpose_jax.data.types import Person2D
from mvpose_jax.evaluate.ranking import average_precision
from mvpose_jax.evaluate.results import as_dataset, as_list, parse_detection, score_of
from mvpose_jax.skeleton import JOINT_NAMES, NUM_JOINTS, PCK_GROUPS

__all__ = [
    "PCK_COLUMNS",
    "annotated_joints",
    "best_operating_point",
    "box_coverage",
    "detect2d",
    "format_pck",
    "keypoint_box",
    "match_detection",
    "pck2d",
    "pck_per_joint",
    "person_size",
]

PCK_COLUMNS = ("Head", "Shou", "Hip", "Elbo", "Wris")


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


def annotated_joints(kp: np.ndarray) -> np.ndarray:
    """(J,) bool: the joints of (J, >= 2) keypoints that are not at (0, 0), MVOR's mark of
    an unannotated (or absent) joint."""
    kp = np.asarray(kp)
    return ~((kp[:, 0] == 0) & (kp[:, 1] == 0))


def person_size(gt: np.ndarray) -> float:
    """A ground-truth person's size in MVOR's PCK rule: ``max side + 1`` of the box of its
    annotated joints ((J, 3) (u, v, visibility), (0, 0) = unannotated); 0 with none."""
    gt = np.asarray(gt, np.float64)
    ok = annotated_joints(gt)
    if not ok.any():
        return 0.0
    g = gt[ok, :2]
    return float(np.max(g.max(0) - g.min(0) + 1))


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
    gt_ok = annotated_joints(gt)
    if not gt_ok.any():
        return np.zeros(pred.shape[0], bool)
    pred_ok = ~np.isnan(pred).any(1) & annotated_joints(pred)
    size = person_size(gt)
    dist = np.linalg.norm(np.where(pred_ok[:, None], pred, 0.0) - gt[:, :2], axis=1)
    return gt_ok & pred_ok & (dist <= thresh * size)


def _pck_columns(per_joint: np.ndarray) -> dict[str, float]:
    """Per-joint rates (10,) → MVOR's five columns (left/right and head/neck averaged)."""
    return {name: float(np.mean(per_joint[list(PCK_GROUPS[name])])) for name in PCK_COLUMNS}


def _gt_box(person: Person2D) -> np.ndarray:
    return keypoint_box(np.where(person.valid[:, None], person.keypoints[:, :2], np.nan))


def _detections_per_image(
    ds: MVORDataset, dets: list, source: str, keypoints: str = "auto"
) -> dict[int, list]:
    """image id → [(joints (10, 2), box points (K, 2), score)] of a detections list."""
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
        joints, box_pts = parse_detection(e, where, keypoints)
        per_image.setdefault(iid, []).append((joints, box_pts, score_of(e, where)))
    return per_image


def _image_detections(per_image: dict[int, list], iid: int):
    """(detections, (D, 4) keypoint boxes with NaN rows where there is none, (D,) scores) of
    one image of :func:`_detections_per_image`'s result."""
    cand = per_image.get(iid, [])
    boxes = np.array(
        [keypoint_box(b) if keypoint_box(b) is not None else np.full(4, np.nan) for _, b, _ in cand]
    ).reshape(-1, 4)
    return cand, boxes, np.array([s for _, _, s in cand])


def pck2d(
    gt,
    detections,
    thresh: float = 0.2,
    *,
    overlap: float = 0.3,
    return_rows: bool = False,
    keypoints: str = "auto",
) -> dict:
    """MVOR's 2D PCK of detections against the ground truth (``eval_pck_2dpose.py``).

    Every ground-truth person with keypoints (``only_bbox`` = 0 and at least one annotated
    joint) is matched to the highest-scoring detection of its image whose keypoint box
    covers more than ``overlap`` of the person's keypoint box (:func:`match_detection`); a
    detection may serve several people. A joint is correct by :func:`pck_per_joint`.
    Unmatched people and unannotated joints count as wrong. Left/right joints are averaged;
    the Head column averages head and neck; the mean is over the five columns. Ties in score
    go to the detection listed first (MVOR's script picks the first detection of the image
    with that score even when it does not overlap; this one only picks among overlapping
    detections). Only the order of the scores matters.

    Args:
      gt: MVOR annotation path, dict or :class:`MVORDataset`.
      detections: path of a JSON results list, or the list itself (entries as
        :func:`~mvpose_jax.evaluate.results.parse_detection` reads them).
      thresh: PCK threshold as a fraction of the person size.
      overlap: box coverage a detection needs to be matched to a person.
      return_rows: also return ``rows``: per ground-truth person its ``image_ids``,
        ``correct`` (P, J) joints and ``size`` (the PCK normaliser, :func:`person_size`),
        e.g. for bootstrap intervals over images or PCK by person size.
      keypoints: which keys of an entry are read: "auto" (``coco_keypoints`` when present,
        as MVOR's script), "keypoints" (the 10 joints, a predicted neck included) or
        "coco_keypoints" (:func:`~mvpose_jax.evaluate.results.parse_detection`).

    Returns:
      dict with the five columns ``Head Shou Hip Elbo Wris`` and ``mean`` in percent,
      ``per_joint`` (percent by joint name), ``num_persons``, ``num_matched``,
      ``num_detections``, ``thresh``.

    Raises:
      ValueError: for a detection of an image the ground truth does not have, a malformed
        entry (naming its index and key), or a ground truth without annotated people.
    """
    ds = as_dataset(gt)
    dets, source = as_list(detections, "detections")
    if not thresh > 0:
        raise ValueError(f"pck2d: thresh must be > 0, got {thresh}")
    per_image = _detections_per_image(ds, dets, source, keypoints)
    rows, row_images, sizes, matched = [], [], [], 0
    for iid in ds.images:
        cand, boxes, scores = _image_detections(per_image, iid)
        for person in ds.persons2d(iid):
            if person.only_bbox or not person.valid.any():
                continue
            k = match_detection(_gt_box(person), boxes, scores, overlap)
            row_images.append(iid)
            sizes.append(person_size(person.keypoints))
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
        out["rows"] = {
            "image_ids": np.asarray(row_images, np.int64),
            "correct": np.stack(rows),
            "size": np.asarray(sizes, np.float64),
        }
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
    ds = as_dataset(gt)
    dets, source = as_list(detections, "detections")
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
        joints, box_pts = parse_detection(e, where)
        parsed.append((iid, joints, keypoint_box(box_pts), score_of(e, where)))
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


def _kept_per_limit(detections: list[dict], limits: Sequence[int], where: str):
    """(L, the ``L`` best-scoring detections of every image) for each limit, ascending."""
    if not detections:
        raise ValueError(f"{where}: no detections")
    by_image: dict[int, list[dict]] = {}
    for e in detections:
        by_image.setdefault(int(e["image_id"]), []).append(e)
    ranked = [sorted(dets, key=lambda d: -float(d["score"])) for dets in by_image.values()]
    for limit in sorted({int(x) for x in limits}):
        if limit < 1:
            raise ValueError(f"{where}: limits must be >= 1, got {limit}")
        yield limit, [e for dets in ranked for e in dets[:limit]]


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
    best, per_limit = None, {}
    for limit, kept in _kept_per_limit(detections, limits, "best_operating_point"):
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


def best_pck_operating_point(
    gt,
    detections: list[dict],
    *,
    limits: Sequence[int] = (1, 2, 3, 4, 5, 6, 7, 8),
    thresh: float = 0.2,
    num_thresholds: int = 40,
) -> dict:
    """The score threshold and per-image detection limit with the highest mean PCK
    (:func:`pck2d`, the measure Table 1 reports).

    For every limit L the ``L`` best-scoring detections of each image are kept; thresholds
    are tried half-way between consecutive distinct scores at ``num_thresholds`` evenly
    spaced ranks of the kept scores, and below every score (all kept). The best (threshold,
    L) wins; ties: the higher threshold, then the smaller L. ``score > threshold``
    reproduces the choice.

    Returns:
      dict with ``threshold``, ``max_per_image``, ``pck`` (mean, %), ``criterion`` and
      ``per_limit`` (the best mean PCK of each limit).
    """
    best, per_limit, last = None, {}, (-1, None)
    for limit, kept in _kept_per_limit(detections, limits, "best_pck_operating_point"):
        if len(kept) == last[0]:  # no image has more detections: the same sweep again
            per_limit[limit] = last[1]
            continue
        sc = np.unique([float(e["score"]) for e in kept])  # ascending, distinct
        ranks = np.unique(np.linspace(0, len(sc) - 1, num_thresholds).round().astype(int))
        # descending thresholds: the first of equal PCK (the highest) is kept
        cuts = [(sc[i - 1] + sc[i]) / 2 for i in ranks[::-1] if i > 0] + [sc[0] - 1.0]
        top = None
        for t in cuts:
            pck = float(
                pck2d(gt, [e for e in kept if float(e["score"]) > t], thresh=thresh)["mean"]
            )
            if top is None or pck > top[0] + 1e-9:
                top = (pck, float(t))
        per_limit[limit] = top[0]
        last = (len(kept), top[0])
        if best is None or top[0] > best["pck"] + 1e-9:
            best = {"threshold": top[1], "max_per_image": limit, "pck": top[0]}
    best["criterion"] = f"max mean PCK@{thresh} (MVOR protocol) of the kept detections"
    best["per_limit"] = per_limit
    return best


def format_pck(result: dict) -> str:
    """MVOR's two-line PCK print: ``[Head Shou  Hip Elbo Wris] [ mean ]``."""
    vals = " ".join(f"{result[c]:4.1f}" for c in PCK_COLUMNS)
    return (
        f"  PCK results (thresh {result['thresh']:g}, {result['num_persons']} persons, "
        f"{result['num_matched']} matched)\n"
        f"[Head Shou  Hip Elbo Wris] [ mean ]\n[{vals}] [ {result['mean']:.1f} ]"
    )
