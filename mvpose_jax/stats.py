"""Bootstrap confidence intervals over independent units (images, frames, skeletons)."""

from __future__ import annotations

import numpy as np


def _unit_sums(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x.reshape(x.shape[0], -1).sum(1) if x.ndim > 1 else x


def bootstrap_ratio(
    hits, counts, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(estimate, low, high) of Σ hits / Σ counts, resampling units with replacement.

    Args:
      hits, counts: (N, ...) per-unit numerators and denominators (summed over the trailing
        axes), e.g. correct and annotated parts of each image.
      n_boot: bootstrap resamples; seed: their generator's seed; level: interval coverage.

    Returns NaNs when nothing is counted.
    """
    h, c = _unit_sums(hits), _unit_sums(counts)
    if h.shape != c.shape:
        raise ValueError(f"bootstrap_ratio: hits {h.shape} and counts {c.shape} differ")
    if c.sum() <= 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(c), (int(n_boot), len(c)))
    num, den = h[idx].sum(1), c[idx].sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        stats = num / den
    stats = stats[np.isfinite(stats)]
    a = (1 - level) / 2
    return float(h.sum() / c.sum()), float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def bootstrap_mean(x, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95):
    """(mean, low, high) of per-unit values ``x`` (N,), NaN entries left out."""
    x = np.asarray(x, np.float64).reshape(-1)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    return bootstrap_ratio(x, np.ones_like(x), n_boot=n_boot, seed=seed, level=level)


def bootstrap_ratio_difference(
    hits_a, counts_a, hits_b, counts_b, *, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(estimate, low, high) of ratio(a) − ratio(b) measured on the same units (paired)."""
    ha, ca, hb, cb = (_unit_sums(v) for v in (hits_a, counts_a, hits_b, counts_b))
    if not (ha.shape == ca.shape == hb.shape == cb.shape):
        raise ValueError("bootstrap_ratio_difference: a and b must hold the same units")
    if ca.sum() <= 0 or cb.sum() <= 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ca), (int(n_boot), len(ca)))
    with np.errstate(invalid="ignore", divide="ignore"):
        d = ha[idx].sum(1) / ca[idx].sum(1) - hb[idx].sum(1) / cb[idx].sum(1)
    d = d[np.isfinite(d)]
    a = (1 - level) / 2
    est = ha.sum() / ca.sum() - hb.sum() / cb.sum()
    return float(est), float(np.quantile(d, a)), float(np.quantile(d, 1 - a))


def format_ci(est: float, lo: float, hi: float, scale: float = 100.0, digits: int = 1) -> str:
    """ "12.3 [10.1, 14.2]" (values times ``scale``)."""
    if not np.isfinite(est):
        return "n/a"
    f = f"{{:.{digits}f}}"
    return f"{f.format(scale * est)} [{f.format(scale * lo)}, {f.format(scale * hi)}]"


__all__ = ["bootstrap_mean", "bootstrap_ratio", "bootstrap_ratio_difference", "format_ci"]
