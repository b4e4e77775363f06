"""A detector's evaluation: peak locations of its score maps, per-part peak PCK and hits on
annotated views, and the PCK columns they give."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.detector.calibration import peak_events
from mvpose_jax.detector.data import DetectorData, augment_sample, data_from_mvor
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.detector.model import OUTPUT_STRIDE, forward_logits
from mvpose_jax.skeleton import JOINT_NAMES, PCK_GROUPS

__all__ = [
    "PEAK_PCK_COLUMNS",
    "evaluate_pck",
    "image_logits",
    "original_keypoints",
    "peak_hits",
    "peak_locations",
    "peak_pck",
    "peak_pck_columns",
    "peak_results",
]

_forward_logits = jax.jit(forward_logits, static_argnums=0)


def peak_locations(logits: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Per image and part, the arg-max cell in original-image pixels and its score.

    Args:
      logits: (B, h, w, J) logits.
      scale: the network-input scale.

    Returns:
      uv: (B, J, 2) original-image pixels of the peaks; score: (B, J) sigmoid scores.
    """
    b, h, w, j = logits.shape
    flat = np.transpose(logits, (0, 3, 1, 2)).reshape(b, j, h * w)
    idx = flat.argmax(-1)
    r, c = idx // w, idx % w
    uv = np.stack([OUTPUT_STRIDE * c + CELL_OFFSET, OUTPUT_STRIDE * r + CELL_OFFSET], -1) / scale
    score = 1.0 / (1.0 + np.exp(-np.take_along_axis(flat, idx[..., None], -1)[..., 0]))
    return uv, score


def peak_pck(peaks: np.ndarray, keypoints: np.ndarray, alpha: float = 0.2) -> dict:
    """Per-part peak PCK (MVOR threshold): is each part's single peak on some annotated joint?

    For every image and part with at least one annotated ground-truth joint, the part's
    peak counts as correct when it lies within ``alpha * (max side + 1)`` of the keypoint
    box (of that person's annotated joints) from the same joint of any person.

    Args:
      peaks: (N, J, 2) peak pixels (original image).
      keypoints: (N, P, J, 3) ground truth in the same pixels, vis 0 = absent.
      alpha: the PCK factor (0.2 in MVOR).

    Returns:
      dict with per-joint accuracies (JOINT_NAMES), the paper's groups (PCK_GROUPS) and
      "mean" (over all counted image-part pairs), all in [0, 1] (NaN if a part is never
      annotated), plus "count".
    """
    hit, counted = peak_hits(peaks, keypoints, alpha)
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        n = counted[:, j].sum()
        out[name] = float(hit[:, j].sum() / n) if n else float("nan")
    for g, joints in PCK_GROUPS.items():
        n = counted[:, list(joints)].sum()
        out[g] = float(hit[:, list(joints)].sum() / n) if n else float("nan")
    out["mean"] = float(hit[counted].mean()) if counted.any() else float("nan")
    out["count"] = int(counted.sum())
    return out


def peak_hits(
    peaks: np.ndarray, keypoints: np.ndarray, alpha: float = 0.2
) -> tuple[np.ndarray, np.ndarray]:
    """Per image and part of :func:`peak_pck`: (correct (N, J) bool, annotated (N, J) bool)."""
    vis = keypoints[..., 2] > 0  # (N, P, J)
    big = 1e9
    lo = np.where(vis[..., None], keypoints[..., :2], big).min(2)  # (N, P, 2)
    hi = np.where(vis[..., None], keypoints[..., :2], -big).max(2)
    has = vis.any(-1)
    side = np.where(has, np.max(hi - lo, -1), 0.0)
    thr = alpha * (side + 1.0)  # (N, P)
    dist = np.linalg.norm(keypoints[..., :2] - peaks[:, None], axis=-1)  # (N, P, J)
    hit = (vis & (dist <= thr[..., None])).any(1)  # (N, J)
    return hit, vis.any(1)


def image_logits(
    graphdef_eval,
    params,
    batch_stats,
    data: DetectorData,
    modality: str,
    batch_size: int = 8,
    depth_norm: str = "metres",
) -> np.ndarray:
    """(N, h, w, J) logits (with the model's calibration) of un-augmented whole images."""
    out = []
    for start in range(0, len(data), batch_size):
        xs = [
            augment_sample(data, i, None, None, modality, depth_norm)[0]
            for i in range(start, min(start + batch_size, len(data)))
        ]
        out.append(
            np.asarray(
                jax.device_get(
                    _forward_logits(graphdef_eval, (params, batch_stats), jnp.asarray(np.stack(xs)))
                )
            )
        )
    return np.concatenate(out)


def evaluate_pck(
    graphdef_eval,
    params,
    batch_stats,
    data: DetectorData,
    modality: str,
    batch_size: int = 8,
    alpha: float = 0.2,
    depth_norm: str = "metres",
) -> dict:
    """Per-part peak PCK of a model on un-augmented samples (see :func:`peak_pck`)."""
    logits = image_logits(
        graphdef_eval, params, batch_stats, data, modality, batch_size, depth_norm
    )
    return peak_pck(peak_locations(logits, data.scale)[0], original_keypoints(data), alpha)


def original_keypoints(data: DetectorData) -> np.ndarray:
    """(N, P, J, 3) ground truth of ``data`` in original-image pixels."""
    gt = data.keypoints.copy()
    gt[..., :2] /= data.scale
    return gt


#: the columns of a peak-PCK table: the five part groups and the mean over annotated parts.
PEAK_PCK_COLUMNS = (*PCK_GROUPS, "mean")


def peak_pck_columns(hit: np.ndarray, counted: np.ndarray) -> dict:
    """Per-image (hits, counts) of each column of :data:`PEAK_PCK_COLUMNS`, e.g. for
    :func:`mvpose_jax.stats.bootstrap_ratio` over images."""
    out = {}
    for g, joints in PCK_GROUPS.items():
        out[g] = (hit[:, list(joints)].sum(1), counted[:, list(joints)].sum(1))
    out["mean"] = ((hit & counted).sum(1), counted.sum(1))
    return out


def peak_results(model, cfg, dataset, max_frames: int = 0, radius: float | None = None) -> dict:
    """Peak hits (and, with ``radius``, calibration events) of a detector on the views of an
    MVOR-layout dataset.

    Args:
      model: the detector (eval mode); cfg: its config (``data.scale``, ``data.modality``).
      dataset: an ``MVORDataset`` with its image root.
      max_frames: the first frames only (0 = all).
      radius: the training positive radius (network pixels) for the calibration events.

    Returns:
      {"hit", "counted": (N, J) bool per image and part, "images", and with ``radius``
      "peak", "event"}.
    """
    data = data_from_mvor(
        dataset,
        scale=float(cfg.data.scale),
        modality=cfg.data.modality,
        max_persons=int(cfg.data.get("max_persons", 8)),
        max_frames=None if max_frames <= 0 else max_frames,
    )
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    logits = image_logits(
        graphdef,
        params,
        batch_stats,
        data,
        cfg.data.modality,
        depth_norm=cfg.data.get("depth_norm", "metres"),
    )
    gt = original_keypoints(data)
    hit, counted = peak_hits(peak_locations(logits, data.scale)[0], gt)
    out = {"hit": hit, "counted": counted, "images": len(data)}
    if radius is not None:
        out["peak"], out["event"] = peak_events(logits, gt, data.scale, radius / data.scale)
    return out
