"""Where MVOR's 2D PCK loses its points: people without a skeleton, people given a
neighbour's skeleton, and the kind of every wrong joint."""

from __future__ import annotations

import numpy as np

from mvpose_jax.evaluate.pck import (
    PCK_COLUMNS,
    _detections_per_image,
    _gt_box,
    _image_detections,
    _pck_columns,
    annotated_joints,
    match_detection,
    pck_per_joint,
    person_size,
)
from mvpose_jax.evaluate.results import as_dataset, as_list
from mvpose_jax.skeleton import FLIP_PERM, JOINT_NAMES, NUM_JOINTS

__all__ = ["JOINT_KINDS", "NEIGHBOUR_CAUSES", "OUTCOMES", "format_failures", "pck_failures"]

#: what happens to an annotated person under MVOR's matching.
OUTCOMES = ("unmatched", "neighbour's skeleton", "own skeleton")
#: why a person was given a neighbour's skeleton: one of the detections is the person's own
#: (it fits this person best) but a neighbour's, scored higher, covers the person's box too
#: (the matching's choice), or none of the detections is the person's (the decoder's).
NEIGHBOUR_CAUSES = ("own skeleton outscored", "no own skeleton")
#: what a joint of a person matched to its own skeleton is.
JOINT_KINDS = ("correct", "other side", "on a neighbour", "elsewhere", "unannotated")


def _radius(kp: np.ndarray, thresh: float) -> float:
    return thresh * person_size(kp)


def _joint_kind(j: int, pred: np.ndarray, kp: np.ndarray, others: list, radius: float) -> int:
    ok = annotated_joints(kp)
    if not ok[j]:
        return 4
    near = lambda a, b: np.linalg.norm(a - b) <= radius
    if near(pred[j], kp[j, :2]):
        return 0
    f = FLIP_PERM[j]
    if ok[f] and near(pred[j], kp[f, :2]):
        return 1
    for q in others:
        qok = annotated_joints(q)
        if any(qok[i] and near(pred[j], q[i, :2]) for i in range(NUM_JOINTS)):
            return 2
    return 3


def pck_failures(gt, detections, thresh: float = 0.2, *, overlap: float = 0.3) -> dict:
    """Breaks MVOR's 2D PCK (:func:`~mvpose_jax.evaluate.pck.pck2d`, same matching) down.

    Each annotated person is *unmatched* (no detection's box covers more than ``overlap``
    of its box), given a *neighbour's skeleton* (its matched detection has more
    PCK-correct joints on another annotated person of the image) or its *own skeleton*.
    A person given a neighbour's skeleton is split by cause (:data:`NEIGHBOUR_CAUSES`): the
    *own skeleton outscored* when some detection of the image has at least one correct
    joint on the person and fits it best, so MVOR's many-to-one matching (the
    highest-scoring detection covering the box) chose the neighbour's; *no own skeleton*
    otherwise, a decoding failure. Even the truth's own skeletons, in any score order where
    a larger person's skeleton outscores a smaller one behind it, give the first.
    Each joint of the last kind is *correct*, on the person's *other side* (within the PCK
    radius of the opposite left/right joint), *on a neighbour* (within the radius of any
    joint of another annotated person), *elsewhere*, or *unannotated*. The side-agnostic
    PCK reads every matched skeleton mirrored (left/right labels swapped) wherever that
    makes more of the person's joints correct.

    Returns:
      dict with ``persons``, ``outcomes`` (share of persons per :data:`OUTCOMES`),
      ``neighbour_causes`` (share of all persons per :data:`NEIGHBOUR_CAUSES`; the two sum
      to the neighbour's-skeleton outcome),
      ``joints`` (joint name → share per :data:`JOINT_KINDS`, over own-skeleton persons),
      ``own_correct`` (share of correct joints of own-skeleton persons), ``pck`` and
      ``pck_side_agnostic`` (MVOR's five columns and ``mean``, percent).
    """
    ds = as_dataset(gt)
    dets, source = as_list(detections, "detections")
    per_image = _detections_per_image(ds, dets, source)
    outcome = np.zeros(len(OUTCOMES))
    causes = np.zeros(len(NEIGHBOUR_CAUSES))
    kinds = np.zeros((NUM_JOINTS, len(JOINT_KINDS)))
    rows, rows_any = [], []
    for iid in ds.images:
        cand, boxes, scores = _image_detections(per_image, iid)
        people = [p for p in ds.persons2d(iid) if not p.only_bbox and p.valid.any()]
        kps = [np.asarray(p.keypoints, np.float64) for p in people]
        # fit[d, q]: PCK-correct joints of detection d on annotated person q
        fit = np.array(
            [[pck_per_joint(pred, q, thresh).sum() for q in kps] for pred, *_ in cand]
        ).reshape(len(cand), len(kps))
        for i, person in enumerate(people):
            k = match_detection(_gt_box(person), boxes, scores, overlap)
            if k < 0:
                outcome[0] += 1
                rows.append(np.zeros(NUM_JOINTS, bool))
                rows_any.append(rows[-1])
                continue
            pred = cand[k][0]
            correct = pck_per_joint(pred, kps[i], thresh)
            mirrored = pck_per_joint(pred[FLIP_PERM], kps[i], thresh)
            rows.append(correct)
            rows_any.append(mirrored if mirrored.sum() > correct.sum() else correct)
            if fit[k].max() > fit[k, i]:
                outcome[1] += 1
                # own skeleton outscored: a detection with a correct joint on i fits i best
                has_own = np.any((fit[:, i] > 0) & (fit[:, i] >= fit.max(axis=1)))
                causes[0 if has_own else 1] += 1
                continue
            outcome[2] += 1
            others = kps[:i] + kps[i + 1 :]
            radius = _radius(kps[i], thresh)
            for j in range(NUM_JOINTS):
                kinds[j, _joint_kind(j, pred, kps[i], others, radius)] += 1
    if not rows:
        raise ValueError(f"pck_failures: the ground truth {ds.source} has no person with keypoints")

    def columns(r):
        cols = {n: 100 * v for n, v in _pck_columns(np.mean(r, axis=0)).items()}
        return cols | {"mean": float(np.mean([cols[n] for n in PCK_COLUMNS]))}

    own = kinds.sum(1, keepdims=True)
    return {
        "persons": len(rows),
        "outcomes": dict(zip(OUTCOMES, (outcome / len(rows)).tolist())),
        "neighbour_causes": dict(zip(NEIGHBOUR_CAUSES, (causes / len(rows)).tolist())),
        "joints": {
            name: dict(zip(JOINT_KINDS, (kinds[j] / max(own[j, 0], 1)).tolist()))
            for j, name in enumerate(JOINT_NAMES)
        },
        "own_correct": float(kinds[:, 0].sum() / max(kinds.sum(), 1)),
        "pck": columns(rows),
        "pck_side_agnostic": columns(rows_any),
    }


def format_failures(f: dict, title: str) -> str:
    """A text table of :func:`pck_failures`."""
    o = f["outcomes"]
    lines = [
        title,
        f"  {f['persons']} annotated persons: "
        + ", ".join(f"{k} {100 * v:.1f} %" for k, v in o.items())
        + f"; {100 * f['own_correct']:.1f} % of the own-skeleton joints correct",
        "  neighbour's skeleton by cause: "
        + ", ".join(f"{k} {100 * v:.1f} %" for k, v in f["neighbour_causes"].items()),
        f"  PCK mean {f['pck']['mean']:.1f}; side-agnostic (a skeleton read mirrored where "
        f"that is better) {f['pck_side_agnostic']['mean']:.1f}",
        f"  {'joint (own skeletons, %)':26s}" + "".join(f"{k:>16s}" for k in JOINT_KINDS),
    ]
    for name, row in f["joints"].items():
        lines.append(f"  {name:26s}" + "".join(f"{100 * row[k]:16.1f}" for k in JOINT_KINDS))
    return "\n".join(lines)
