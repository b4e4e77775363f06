"""Average precision of a ranked precision-recall curve."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["average_precision"]


def average_precision(recall: Sequence[float], precision: Sequence[float]) -> float:
    """Area under the monotone precision envelope of a ranked PR curve (all points).

    All-point interpolation, as PASCAL VOC 2010 and later.

    Args:
      recall: (N,) non-decreasing recall after each ranked prediction.
      precision: (N,) precision after each ranked prediction.
    """
    r = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    steps = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[steps + 1] - r[steps]) * p[steps + 1]))
