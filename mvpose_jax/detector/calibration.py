"""Calibration of the part scores: peak events, a logistic fit of the logits, reliability, ECE.

Training samples three negatives per positive, so the raw sigmoid over-states the odds of a
part by about the ratio of all negatives to the sampled ones; later stages read the scores
as probabilities. The event calibrated is the one the detector is trained for, read at each
map's peak: "a true joint of this part lies within the positive radius of the peak cell".
For every image and part the peak logit and that event are recorded
(:func:`peak_events`); a logistic map ``sigmoid(slope * logit + offset)`` is fitted on
validation rigs (:func:`fit_calibration`) and stored in the model (``model.calibration``);
the expected calibration error (:func:`expected_calibration_error`) is measured on test rigs.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit

from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.detector.model import OUTPUT_STRIDE


def peak_events(
    logits: np.ndarray, keypoints: np.ndarray, scale: float, radius_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Peak logit and "a true joint lies within ``radius_px`` of the peak" per image and part.

    Args:
      logits: (B, h, w, J) logits of whole images at input scale ``scale``.
      keypoints: (B, P, J, 3) ground truth in original-image pixels (vis 0 = absent).
      scale: network input scale.
      radius_px: the positive radius in original-image pixels (``train.radius / scale``).

    Returns:
      peak_logit (B, J) float64 and hit (B, J) bool.
    """
    b, h, w, j = logits.shape
    flat = np.transpose(logits, (0, 3, 1, 2)).reshape(b, j, h * w)
    idx = flat.argmax(-1)
    peak = np.take_along_axis(flat, idx[..., None], -1)[..., 0].astype(np.float64)
    r, c = idx // w, idx % w
    uv = np.stack([OUTPUT_STRIDE * c + CELL_OFFSET, OUTPUT_STRIDE * r + CELL_OFFSET], -1) / scale
    kp = np.asarray(keypoints, np.float64)
    dist = np.linalg.norm(kp[..., :2] - uv[:, None], axis=-1)  # (B, P, J)
    hit = ((kp[..., 2] > 0) & (dist <= radius_px)).any(1)
    return peak, hit


def fit_calibration(
    logits: np.ndarray, labels: np.ndarray, *, l2: float = 1e-4, iters: int = 50
) -> tuple[float, float]:
    """(slope, offset) of the logistic regression of ``labels`` on ``logits`` (Newton steps).

    Raises:
      ValueError: without both positive and negative labels, or with non-finite logits.
    """
    x = np.asarray(logits, np.float64).reshape(-1)
    y = np.asarray(labels, np.float64).reshape(-1)
    if x.shape != y.shape or x.size == 0:
        raise ValueError(f"fit_calibration: {x.size} logits and {y.size} labels")
    if not np.all(np.isfinite(x)):
        raise ValueError("fit_calibration: non-finite logits")
    if y.min() == y.max():
        raise ValueError("fit_calibration: needs both positive and negative events")
    design = np.stack([x, np.ones_like(x)], 1)

    def loss(t):
        z = design @ t
        return np.mean(np.logaddexp(0.0, z) - y * z) + 0.5 * l2 * (t[0] - 1.0) ** 2

    theta = np.array([1.0, 0.0])
    current = loss(theta)
    for _ in range(iters):
        p = expit(design @ theta)
        grad = design.T @ (p - y) / x.size + l2 * np.array([theta[0] - 1.0, 0.0])
        hess = (design * (p * (1 - p))[:, None]).T @ design / x.size + l2 * np.diag([1.0, 0.0])
        step = np.linalg.solve(hess + 1e-9 * np.eye(2), grad)
        t = 1.0
        while t > 1e-6 and loss(theta - t * step) > current:  # damped Newton
            t *= 0.5
        theta = theta - t * step
        new = loss(theta)
        if current - new < 1e-12:
            break
        current = new
    if theta[0] <= 0:
        raise ValueError(
            f"fit_calibration: the fitted slope {theta[0]:.3g} is not positive (the peak "
            "scores do not rank the events)"
        )
    return float(theta[0]), float(theta[1])


def apply_calibration(logits, calibration) -> np.ndarray:
    """Probabilities ``sigmoid(slope * logit + offset)``."""
    slope, offset = calibration
    return expit(slope * np.asarray(logits, np.float64) + offset)


def reliability(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> dict:
    """Equal-width reliability bins: per bin the count, mean confidence and event frequency."""
    p = np.asarray(probs, np.float64).reshape(-1)
    y = np.asarray(labels, np.float64).reshape(-1)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, bins - 1)
    count = np.bincount(which, minlength=bins).astype(np.int64)
    conf = np.bincount(which, weights=p, minlength=bins)
    freq = np.bincount(which, weights=y, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf, freq = conf / count, freq / count
    return {"edges": edges, "count": count, "confidence": conf, "frequency": freq}


def expected_calibration_error(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> float:
    """Σ_b (n_b / n) |frequency_b − confidence_b| over equal-width bins."""
    r = reliability(probs, labels, bins)
    n = r["count"].sum()
    if n == 0:
        raise ValueError("expected_calibration_error: no events")
    ok = r["count"] > 0
    return float(np.sum(r["count"][ok] * np.abs(r["frequency"][ok] - r["confidence"][ok])) / n)


__all__ = [
    "apply_calibration",
    "expected_calibration_error",
    "fit_calibration",
    "peak_events",
    "reliability",
]
