"""Error bounds of floating-point evaluation, for tests that compare two evaluations of one
function or an evaluation against a float64 oracle.

Two programs computing the same sums (XLA's convolution and the same convolution as per-tap
GEMMs, a sharded and an unsharded reduction, JAX and NumPy) round differently: they add in
other orders, block and vectorise reductions differently (AVX2 or AVX-512 lanes), fuse
multiply-adds or not. A fixed tolerance read off one machine fails on another. The helpers
here derive the tolerance from the size of the computation instead, with the classic
worst-case bounds (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed. 2002,
Lemma 3.1, Sec. 3.1 and Sec. 4.2), which hold for every order and blocking of the
additions, so on every CPU:

* a sum of n terms, in any order: ``|computed - exact| <= gamma(n - 1) * sum |terms|``;
* a dot product of length n, with or without FMA: ``|computed - exact| <= gamma(n) *
  sum |x_i * y_i|``;

with ``u = eps / 2`` the unit roundoff of the dtype and ``gamma(n) = n u / (1 - n u)``.
Two evaluations that each meet the bound differ by at most twice it; an evaluation against an
exact (float64) oracle by once it. The bounds are worst cases: typical errors are about
``sqrt(n) u sum |terms|``, so a test at the bound still catches structural mistakes (a
dropped or doubled term moves a result by about one ``|term|``, far more than ``n u`` of
the sum for the sizes used here).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "EPS32",
    "EPS64",
    "assert_within",
    "finite_abs_max",
    "gamma",
    "sum_atol",
    "unit_roundoff",
]

EPS32 = float(np.finfo(np.float32).eps)  # 2**-23
EPS64 = float(np.finfo(np.float64).eps)  # 2**-52


def unit_roundoff(dtype=np.float32) -> float:
    """u = eps / 2: the largest relative error of one rounded operation."""
    return float(np.finfo(dtype).eps) / 2


def gamma(n: int, dtype=np.float32) -> float:
    """``gamma(n) = n u / (1 - n u)``: the relative error bound of n rounded operations."""
    nu = int(n) * unit_roundoff(dtype)
    if not 0 <= nu < 1:
        raise ValueError(f"gamma: n = {n} operations exceed what {np.dtype(dtype)} can bound")
    return nu / (1 - nu)


def sum_atol(n: int, abs_sum, dtype=np.float32, *, evaluations: int = 2, ops: int = 0):
    """Largest difference between evaluations of sums or dot products of n terms.

    Args:
      n: terms per sum (or length of the dot product).
      abs_sum: the sum of the terms' absolute values, a scalar or an array (one per result,
        e.g. ``conv(|x|, |k|)`` for a convolution); compute it in float64.
      dtype: the dtype the sums were evaluated in.
      evaluations: 2 when comparing two rounded evaluations, 1 against an exact oracle.
      ops: further rounded operations on each result after the sum (a scaling, a division,
        a few elementwise steps), each adding at most u relative.

    Returns:
      ``evaluations * gamma(n + ops) * abs_sum`` (an array when ``abs_sum`` is one).
    """
    return evaluations * gamma(n + ops, dtype) * np.asarray(abs_sum, np.float64)


def assert_within(actual, desired, atol, what: str = "values") -> None:
    """Asserts ``|actual - desired| <= atol`` elementwise (``atol`` broadcasts, e.g. from
    :func:`sum_atol`), naming the worst entry, its difference and its bound on failure."""
    a, d = np.asarray(actual, np.float64), np.asarray(desired, np.float64)
    if a.shape != d.shape:
        raise AssertionError(f"{what}: shapes differ, {a.shape} and {d.shape}")
    tol = np.broadcast_to(np.asarray(atol, np.float64), a.shape)
    diff = np.abs(a - d)
    bad = ~(diff <= tol)  # NaN differences fail too
    if bad.any():
        worst = np.unravel_index(np.argmax(np.where(bad, diff - tol, -np.inf)), a.shape)
        raise AssertionError(
            f"{what}: {int(bad.sum())} of {a.size} entries beyond their error bound; worst at "
            f"{tuple(int(i) for i in worst)}: |{float(a[worst])!r} - {float(d[worst])!r}| = "
            f"{diff[worst]:.3g} "
            f"> {tol[worst]:.3g}"
        )


def finite_abs_max(a, axis=None):
    """Largest |value| over the finite entries along ``axis`` (0 where there are none): a
    bound on each term a tree or chain energy takes from one table (+-inf terms are exact)."""
    a = np.abs(np.asarray(a, np.float64))
    return np.max(np.where(np.isfinite(a), a, 0.0), axis=axis, initial=0.0)
