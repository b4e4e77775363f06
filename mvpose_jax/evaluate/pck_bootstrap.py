"""Bootstrap intervals of a 2D PCK over test images, alone and paired between two results."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mvpose_jax.skeleton import NUM_JOINTS, PCK_GROUPS
from mvpose_jax.stats import bootstrap_ratio, bootstrap_ratio_difference

__all__ = ["PCK_INTERVAL_COLUMNS", "pck_by_size", "pck_differences", "pck_intervals"]

#: the columns of :func:`pck2d` (the five part groups and their mean, which weighs every
#: joint equally since each group holds two joints).
PCK_INTERVAL_COLUMNS: dict[str, tuple[int, ...]] = {
    **PCK_GROUPS,
    "mean": tuple(range(NUM_JOINTS)),
}


def _image_hits(rows: dict, columns: Mapping[str, tuple[int, ...]]):
    """(image index of each person, number of images, {column: (hits, counts) per image})."""
    ids, correct = np.asarray(rows["image_ids"]), np.asarray(rows["correct"], bool)
    images, inv = np.unique(ids, return_inverse=True)
    people = np.bincount(inv, minlength=len(images))
    out = {}
    for name, joints in columns.items():
        hits = np.bincount(inv, weights=correct[:, list(joints)].sum(1), minlength=len(images))
        out[name] = (hits, people * len(joints))
    return out


def pck_intervals(
    report: dict,
    *,
    columns: Mapping[str, tuple[int, ...]] = PCK_INTERVAL_COLUMNS,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """(estimate, low, high) in percent per column of a :func:`pck2d` report made with
    ``return_rows=True``, resampling test images (their people move together).

    Args:
      report: the pck2d report with its ``rows``.
      columns: {name: joint indices}; default pck2d's five groups and ``mean``.
    """
    if "rows" not in report:
        raise ValueError("pck_intervals: the report has no rows (call pck2d with return_rows=True)")
    out = {}
    for name, (hits, counts) in _image_hits(report["rows"], columns).items():
        est, lo, hi = bootstrap_ratio(hits, counts, n_boot=n_boot, seed=seed)
        out[name] = (100 * est, 100 * lo, 100 * hi)
    return out


def pck_differences(
    report_a: dict,
    report_b: dict,
    *,
    columns: Mapping[str, tuple[int, ...]] = PCK_INTERVAL_COLUMNS,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """Paired (estimate, low, high) of PCK(a) − PCK(b) in points per column, resampling test
    images; both reports must score the same people (the same ground truth)."""
    for r in (report_a, report_b):
        if "rows" not in r:
            raise ValueError(
                "pck_differences: a report has no rows (call pck2d with return_rows=True)"
            )
    ra, rb = report_a["rows"], report_b["rows"]
    if not np.array_equal(ra["image_ids"], rb["image_ids"]):
        raise ValueError("pck_differences: the reports hold different people")
    ha, hb = _image_hits(ra, columns), _image_hits(rb, columns)
    out = {}
    for name in columns:
        est, lo, hi = bootstrap_ratio_difference(*ha[name], *hb[name], n_boot=n_boot, seed=seed)
        out[name] = (100 * est, 100 * lo, 100 * hi)
    return out


def pck_by_size(
    report: dict,
    edges,
    *,
    columns: Mapping[str, tuple[int, ...]] = PCK_INTERVAL_COLUMNS,
    n_boot: int = 2000,
    seed: int = 0,
) -> list[dict]:
    """PCK of the people in each size bin, with bootstrap intervals over their images.

    The size is the PCK normaliser (``max side + 1`` of the box of a person's annotated
    joints, :func:`~mvpose_jax.evaluate.pck.person_size`, in the image's pixels), so the
    bins say how PCK falls with the pixels a person covers.

    Args:
      report: a :func:`pck2d` report made with ``return_rows=True``.
      edges: increasing bin edges, bin i = [edges[i], edges[i + 1]).
      columns: {name: joint indices}; default pck2d's five groups and ``mean``.

    Returns:
      per bin ``{"lo", "hi", "persons", "pck": {column: (estimate, low, high)} }`` in
      percent; ``pck`` is empty for a bin without people.
    """
    if "rows" not in report or "size" not in report["rows"]:
        raise ValueError(
            "pck_by_size: the report has no rows with sizes (call pck2d with return_rows=True)"
        )
    edges = np.asarray(edges, np.float64)
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(f"pck_by_size: edges must increase, got {edges.tolist()}")
    rows = report["rows"]
    size = np.asarray(rows["size"], np.float64)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (size >= lo) & (size < hi)
        sub = {"rows": {k: np.asarray(v)[m] for k, v in rows.items()}}
        pck = pck_intervals(sub, columns=columns, n_boot=n_boot, seed=seed) if m.any() else {}
        out.append({"lo": float(lo), "hi": float(hi), "persons": int(m.sum()), "pck": pck})
    return out
