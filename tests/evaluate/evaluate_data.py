"""Ground truth and result lists the evaluate tests build (shared by tests/evaluate)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mvpose_jax import geometry as geo
from mvpose_jax.data.mvor import MVORWriter, image_id_of, multiview_id
from mvpose_jax.data.types import MultiViewFrame, Person2D, Person3D
from mvpose_jax.skeleton import (
    NUM_JOINTS,
)

REPO = Path(__file__).resolve().parents[2]


RIG = geo.make_rig([geo.make_camera([500.0, 500.0], [320.0, 240.0], np.eye(4))])


def gt_json(
    images2d: list[list[np.ndarray]] | None = None, frames3d: list[list[np.ndarray]] | None = None
) -> dict:
    """Ground truth with one single-view frame per entry.

    images2d[i]: the (10, 3) keypoints of the people of image i (None = only_bbox person).
    frames3d[i]: the (10, 3) joints (NaN = missing) of the people of frame i.
    """
    n = max(len(images2d or []), len(frames3d or []))
    w = MVORWriter("/nonexistent")
    for i in range(n):
        iid = image_id_of(1, 1, i)
        p2 = []
        for k, kp in enumerate((images2d or [[]] * n)[i] if images2d and i < len(images2d) else []):
            only = kp is None
            kp = np.zeros((NUM_JOINTS, 3)) if only else np.asarray(kp, np.float64)
            p2.append(Person2D(iid, k, "clinician", kp, [0, 0, 1, 1], only_bbox=only))
        p3 = []
        for k, j in enumerate(frames3d[i] if frames3d and i < len(frames3d) else []):
            j = np.asarray(j, np.float64)
            vis = np.where(np.isnan(j).any(1), 0, 2)
            p3.append(Person3D(str(iid), k, np.nan_to_num(j), vis))
        w.add(MultiViewFrame(multiview_id([iid]), (iid,), 1, RIG, persons2d=[p2], persons3d=p3))
    return w.to_json()


def person(rng=None, lo=100, hi=200, missing=()):
    rng = rng or np.random.default_rng(0)
    kp = np.concatenate([rng.uniform(lo, hi, (NUM_JOINTS, 2)), np.full((NUM_JOINTS, 1), 2.0)], 1)
    kp[list(missing)] = 0
    return kp


def det(image_index, kp, score=1.0, key="keypoints"):
    return {
        "image_id": image_id_of(1, 1, image_index),
        "score": score,
        key: np.asarray(kp, np.float64).reshape(-1).tolist(),
    }


def box_person(x1, y1, x2, y2):
    """Keypoints whose box is exactly [x1, y1, x2, y2]."""
    kp = np.zeros((NUM_JOINTS, 3))
    xs = np.linspace(x1, x2, NUM_JOINTS)
    ys = np.linspace(y1, y2, NUM_JOINTS)
    kp[:, 0], kp[:, 1], kp[:, 2] = xs, ys[::-1], 2
    return kp


def pck_oracle(gt: dict, dets: list[dict], thresh: float) -> np.ndarray:
    """MVOR's protocol written out directly, per ground-truth person and joint."""
    rows = []
    for img in gt["images"]:
        mine = [d for d in dets if d["image_id"] == img["id"]]
        for a in gt["annotations"]:
            if a["image_id"] != img["id"] or a["only_bbox"]:
                continue
            g = np.asarray(a["keypoints"], float).reshape(10, 3)
            present = [j for j in range(10) if not (g[j, 0] == 0 and g[j, 1] == 0)]
            if not present:
                continue
            xs, ys = g[present, 0], g[present, 1]
            area = (xs.max() - xs.min() + 1) * (ys.max() - ys.min() + 1)
            best, best_score = None, -np.inf
            for d in mine:
                k = np.asarray(d["keypoints"], float).reshape(10, 3)
                pts = [j for j in range(10) if not (k[j, 0] == 0 and k[j, 1] == 0)]
                if not pts:
                    continue
                iw = min(xs.max(), k[pts, 0].max()) - max(xs.min(), k[pts, 0].min()) + 1
                ih = min(ys.max(), k[pts, 1].max()) - max(ys.min(), k[pts, 1].min()) + 1
                if max(iw, 0) * max(ih, 0) / area > 0.3 and d["score"] > best_score:
                    best, best_score = k, d["score"]
            size = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
            row = np.zeros(10)
            for j in present:
                if best is not None and not (best[j, 0] == 0 and best[j, 1] == 0):
                    row[j] = np.hypot(*(best[j, :2] - g[j, :2])) <= thresh * size
            rows.append(row)
    return np.mean(rows, 0)


def _write(tmp_path, data) -> Path:
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(data))
    return path


def skel(offset=(0.0, 0.0, 3000.0), rng=None):
    rng = rng or np.random.default_rng(0)
    return rng.normal(0, 200, (NUM_JOINTS, 3)) + np.asarray(offset)


def pred3(frame_index, joints, score=1.0, support=1):
    return {
        "image_ids": str(image_id_of(1, 1, frame_index)),
        "keypoints3D": [None if np.isnan(c) else float(c) for c in np.asarray(joints).reshape(-1)],
        "score": score,
        "support": support,
    }
