"""A detector's per-part peak hits on a dataset's views, and the PCK columns they give."""

from __future__ import annotations

import numpy as np
from flax import nnx

from mvpose_jax.detector.calibration import peak_events
from mvpose_jax.detector.data import data_from_mvor
from mvpose_jax.detector.train import image_logits, original_keypoints, peak_hits, peak_locations
from mvpose_jax.skeleton import PCK_GROUPS

__all__ = ["PEAK_PCK_COLUMNS", "peak_pck_columns", "peak_results"]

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
