"""The evaluation inputs: ground truth, 2D detection and 3D prediction lists, read and built."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from mvpose_jax.data.mvor import MVOR_NUM_POINTS3D, MVORDataset, load_mvor
from mvpose_jax.skeleton import NUM_JOINTS, coco17_to_mvor10

__all__ = [
    "Prediction3D",
    "as_dataset",
    "as_list",
    "coco17_to_mvor10_eval",
    "detections_from_arrays",
    "KEYPOINT_SOURCES",
    "parse_detection",
    "parse_keypoints3d",
    "parse_predictions3d",
    "predictions3d_from_arrays",
    "score_of",
]


def as_dataset(gt) -> MVORDataset:
    """The ground truth as an :class:`MVORDataset` (from a JSON path, a dict or a dataset)."""
    if isinstance(gt, MVORDataset):
        return gt
    if isinstance(gt, dict):
        return MVORDataset(gt)
    if isinstance(gt, (str, os.PathLike)):
        return load_mvor(gt)
    raise ValueError(
        f"ground truth must be an MVOR json path, dict or MVORDataset, got {type(gt).__name__}"
    )


def as_list(items, what: str) -> tuple[list, str]:
    """(entries, source name) of a JSON list given as a path or as the list itself."""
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


def score_of(e: dict, where: str) -> float:
    """The finite ``score`` of an entry (a number or a one-element list)."""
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


# ----------------------------------------------------------------------------- 2D detections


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


#: which keypoints of a detection entry are read (:func:`parse_detection`).
KEYPOINT_SOURCES = ("auto", "keypoints", "coco_keypoints")


def parse_detection(e: dict, where: str, source: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """(joints10 (10, 2) NaN = absent, box points (K, 2)) of one 2D detection entry.

    With ``source="auto"``, ``coco_keypoints`` (17 x (x, y, v), COCO order) wins over
    ``keypoints`` (10 x (x, y, v), MVOR order) when both hold values (MVOR's published result
    files carry both and MVOR's script reads the COCO ones); an empty list counts as absent.
    ``source="keypoints"`` or ``"coco_keypoints"`` reads that key only (the COCO joints give
    no neck: MVOR's script, and this reader, put it at the shoulders' mid-point). Both keys
    are checked for their length when present. A point at (0, 0) is absent (MVOR's
    convention; ``v`` is not read).
    """
    if source not in KEYPOINT_SOURCES:
        raise ValueError(
            f"parse_detection: source must be one of {KEYPOINT_SOURCES}, got {source!r}"
        )
    if not isinstance(e, dict):
        raise ValueError(f"{where}: expected an object, got {type(e).__name__}")
    kp10 = _keypoint_list(e, "keypoints", NUM_JOINTS, where)
    kp17 = _keypoint_list(e, "coco_keypoints", 17, where)
    if source == "keypoints":
        kp17 = None
    elif source == "coco_keypoints":
        kp10 = None
    if kp17 is not None:
        key, kp = "coco_keypoints", kp17
    elif kp10 is not None:
        key, kp = "keypoints", kp10
    else:
        wanted = {
            "auto": "give 'keypoints' (10 x (x, y, v), MVOR order) or 'coco_keypoints' "
            "(17 x (x, y, v)); both are missing or empty",
            "keypoints": "'keypoints' (10 x (x, y, v), MVOR order) is missing or empty",
            "coco_keypoints": "'coco_keypoints' (17 x (x, y, v)) is missing or empty",
        }[source]
        raise ValueError(f"{where}: no keypoints: {wanted}")
    xy = kp[:, :2].copy()
    xy[(xy[:, 0] == 0) & (xy[:, 1] == 0)] = np.nan
    if not np.all(np.isfinite(xy) | np.isnan(xy)):
        raise ValueError(f"{where}: '{key}' has infinite coordinates")
    joints = xy if kp is kp10 else coco17_to_mvor10_eval(xy)
    return joints, xy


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


# ----------------------------------------------------------------------------- 3D predictions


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


class Prediction3D:
    """One parsed 3D prediction: its frame, joints (10, 3) mm (0 where missing), validity
    (10,), score, number of supporting views (0 when not given) and index in the list."""

    __slots__ = ("frame_id", "joints", "valid", "score", "support", "index")

    def __init__(self, frame_id, joints, valid, score, support, index):
        self.frame_id, self.joints, self.valid = frame_id, joints, valid
        self.score, self.support, self.index = score, support, index


def parse_predictions3d(ds: MVORDataset, predictions, need_support: bool) -> list[Prediction3D]:
    """The entries of a 3D predictions list (path or list), checked against ``ds``'s frames.

    Each entry is ``{"image_ids": multi-view id, "keypoints3D", "score", "support"}``, in
    millimetres in camera 1's frame; ``keypoints3D`` takes any layout of
    :func:`parse_keypoints3d`. ``support`` (the number of supporting views) is required
    when ``need_support``.
    """
    preds, source = as_list(predictions, "predictions")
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
        out.append(Prediction3D(fid, np.nan_to_num(kp), valid, score_of(e, where), support, i))
    return out
