"""Generalized distance transforms (Felzenszwalb & Huttenlocher) for max-product scores.

For a score line f (higher is better, -inf allowed) and coefficients a > 0, b real::

    D(p) = max_q  f(q) - a (p - q)^2 - b (p - q)

with p, q integer positions along the line. The 2-D transform is separable: first along
the columns index x (each row), then along y (each column), with per-axis coefficients.

Two exact methods are implemented and picked per line length:

- ``"dense"``: all (p, q) pairs in one fused add-and-max, O(n^2) per line but a single
  vectorised reduction. On the 2-core CPU it used about half the CPU time of the
  envelope even at 480 x 640 (bench_ops), so ``"auto"`` uses it for lines of up to
  ``DENSE_MAX_LENGTH`` when no argmax is requested.
- ``"envelope"``: the lower-envelope algorithm (linear time per line) written as one
  ``lax.fori_loop`` of 2n push/pop steps shared by all lines, followed by a vectorised
  evaluation. ``"auto"`` uses it for longer lines and whenever the argmax is requested
  (a dense argmax is a variadic reduction that XLA:CPU does not vectorise).

Either way the returned value is recomputed from the definition at the chosen argmax, so
on integer inputs (e.g. a binary 0 / -inf mask with a = 1, b = 0) the result is exact.
Inputs must be finite or -inf; a line that is entirely -inf gives -inf (argmax 0).
"""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.ops._tracing import count_trace

__all__ = ["DENSE_MAX_LENGTH", "distance_transform_1d", "distance_transform_2d"]

#: lines up to this length use the dense method under ``method="auto"``.
DENSE_MAX_LENGTH = 1024

_METHODS = ("auto", "dense", "envelope")


def _dense_lines(f, a, b, return_argmax: bool):
    n = f.shape[-1]
    p = jnp.arange(n, dtype=jnp.float32)
    d = p[:, None] - p[None, :]  # (p, q)
    cost = a * d * d + b * d
    scores = f[:, None, :] - cost
    if not return_argmax:
        return jnp.max(scores, axis=-1), None
    arg = jnp.argmax(scores, axis=-1).astype(jnp.int32)
    return _value_at(f, arg, a, b), arg


def _value_at(f, arg, a, b):
    n = f.shape[-1]
    d = jnp.arange(n, dtype=jnp.float32) - arg.astype(jnp.float32)
    return jnp.take_along_axis(f, arg, axis=-1) - a * d * d - b * d


def _envelope_lines(f, a, b):
    lines, n = f.shape
    lanes = jnp.arange(lines)
    # A sentinel column at n (score -inf) lets finished lanes idle.
    f_pad = jnp.concatenate([f, jnp.full((lines, 1), -jnp.inf, jnp.float32)], axis=1)

    def step(_, carry):
        # One push-or-pop per lane and step: at most n pushes and n pops per line, so 2n
        # steps finish every lane without a nested data-dependent loop.
        v, z, k, q = carry
        f_q = f_pad[lanes, q]
        live = (q < n) & (f_q > -jnp.inf)
        kc = jnp.maximum(k, 0)
        vk = v[lanes, kc]
        # Abscissa where parabola q overtakes the envelope's last parabola v[k], written
        # as a midpoint plus a correction so no a*q^2 terms are formed (they would cost
        # float32 precision on long lines).
        gap = (q - vk).astype(jnp.float32)
        s = 0.5 * (q + vk).astype(jnp.float32) - (f_q - f[lanes, vk]) / (2.0 * a * gap)
        pop = live & (k >= 0) & (s <= z[lanes, kc])
        push = live & ~pop
        s = jnp.where(k >= 0, s, -jnp.inf)
        slot = k + 1
        v = v.at[lanes, slot].set(jnp.where(push, q, v[lanes, slot]))
        z = z.at[lanes, slot].set(jnp.where(push, s, jnp.inf))
        k = jnp.where(pop, k - 1, jnp.where(push, k + 1, k))
        q = jnp.where(pop, q, jnp.minimum(q + 1, n))
        return v, z, k, q

    init = (
        jnp.zeros((lines, n + 1), jnp.int32),
        jnp.full((lines, n + 2), jnp.inf, jnp.float32),
        jnp.full((lines,), -1, jnp.int32),
        jnp.zeros((lines,), jnp.int32),
    )
    v, z, k, _ = jax.lax.fori_loop(0, 2 * n, step, init)
    # Parabola j (j >= 1) owns the positions p with p + b/(2a) >= z[j]; count breakpoints.
    shift = b / (2.0 * a)
    j = jnp.arange(n + 2)
    used = (j >= 1) & (j <= k[:, None])
    first = jnp.where(used, jnp.clip(jnp.ceil(z - shift), 0, n), n).astype(jnp.int32)
    hist = jnp.zeros((lines, n + 1), jnp.int32).at[lanes[:, None], first].add(1)
    owner = jnp.cumsum(hist, axis=1)[:, :n]
    # Breakpoints carry float32 rounding, so a p next to one may be assigned to the
    # neighbouring parabola; scoring the owner and both envelope neighbours from the
    # definition removes that error.
    top = jnp.maximum(k, 0)[:, None]
    best_arg = None
    for delta in (0, -1, 1):
        cand = jnp.take_along_axis(v, jnp.clip(owner + delta, 0, top), axis=1)
        val = _value_at(f, cand, a, b)
        if best_arg is None:
            best_arg, best_val = cand, val
        else:
            better = val > best_val
            best_arg = jnp.where(better, cand, best_arg)
            best_val = jnp.where(better, val, best_val)
    return jnp.where(k[:, None] >= 0, best_arg, 0)


def _lines_impl(f, a, b, *, method: str, return_argmax: bool):
    count_trace(f"distance_transform_{method}")
    f = f.astype(jnp.float32)
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    if method == "dense":
        return _dense_lines(f, a, b, return_argmax)
    arg = _envelope_lines(f, a, b)
    val = _value_at(f, arg, a, b)
    val = jnp.where(jnp.any(f > -jnp.inf, axis=-1, keepdims=True), val, -jnp.inf)
    return val, (arg if return_argmax else None)


def _resolve_method(method: str, n: int, return_argmax: bool) -> str:
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "auto":
        # A dense argmax is a variadic reduction that XLA's CPU backend does not
        # vectorise (about 20x slower than the dense max), so argmaxes use the envelope.
        return "dense" if n <= DENSE_MAX_LENGTH and not return_argmax else "envelope"
    return method


def _check_coeff(name: str, x):
    """Validates a coefficient when it is concrete; traced values pass through."""
    if isinstance(x, jax.core.Tracer):
        return x
    arr = np.asarray(x)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must be a real number, got {x!r}")
    val = float(arr)
    if math.isnan(val) or math.isinf(val):
        raise ValueError(f"{name} must be finite, got {val}")
    return val


def _check_map(f, min_ndim: int):
    f = jnp.asarray(f)
    if f.ndim < min_ndim:
        raise ValueError(f"f must have at least {min_ndim} dims, got shape {f.shape}")
    if not jnp.issubdtype(f.dtype, jnp.floating):
        raise ValueError(f"f must be a floating array (scores, -inf allowed), got dtype {f.dtype}")
    if any(s == 0 for s in f.shape[-min_ndim:]):
        raise ValueError(f"f must have non-empty transform axes, got shape {f.shape}")
    return f


_lines = jax.jit(_lines_impl, static_argnames=("method", "return_argmax"))


def _transform_last(f, a, b, method: str, return_argmax: bool):
    lead, n = f.shape[:-1], f.shape[-1]
    val, arg = _lines(
        f.reshape(-1, n),
        a,
        b,
        method=_resolve_method(method, n, return_argmax),
        return_argmax=return_argmax,
    )
    val = val.reshape(*lead, n)
    return val, (None if arg is None else arg.reshape(*lead, n))


def distance_transform_1d(f, a, b, *, return_argmax: bool = False, method: str = "auto"):
    """1-D generalized distance transform along the last axis.

    Computes D(p) = max_q f(q) - a (p - q)^2 - b (p - q) for every line of ``f``.

    Args:
      f: (..., n) float scores (finite or -inf); leading axes are independent lines.
      a: scalar > 0, quadratic coefficient (per squared index step).
      b: scalar, linear coefficient (a preferred displacement p - q = -b / (2a)).
      return_argmax: also return the maximising source index q for every p.
      method: ``"auto"`` (dense up to ``DENSE_MAX_LENGTH`` without argmax, else
        envelope), ``"dense"`` or ``"envelope"``. Both are exact on integer-valued
        inputs; on general floats the envelope may pick a source whose score is within
        float32 rounding (~1e-6 relative) of the best one.

    Returns:
      D (..., n) float32, and if ``return_argmax`` also (..., n) int32 argmax q (some
      maximiser; 0 on all -inf lines).

    Raises:
      ValueError: for a <= 0, non-finite or NaN coefficients (when concrete), a
        non-floating f, an empty line, or an unknown method. Traced coefficients are not
        checked: a traced a <= 0 gives meaningless results.
    """
    f = _check_map(f, 1)
    a = _check_coeff("a", a)
    b = _check_coeff("b", b)
    if not isinstance(a, jax.core.Tracer) and a <= 0:
        raise ValueError(f"a must be > 0, got {a}")
    val, arg = _transform_last(f, a, b, method, return_argmax)
    return (val, arg) if return_argmax else val


def _pair(name: str, x):
    if isinstance(x, (tuple, list)):
        if len(x) != 2:
            raise ValueError(f"{name} must be a scalar or a pair ({name}y, {name}x), got {x!r}")
        return tuple(x)
    if isinstance(x, (numbers.Number, np.generic)) or (hasattr(x, "ndim") and x.ndim == 0):
        return (x, x)
    arr = np.asarray(x) if not isinstance(x, jax.core.Tracer) else x
    if arr.shape == (2,):
        return (arr[0], arr[1])
    raise ValueError(
        f"{name} must be a scalar or a pair ({name}y, {name}x), got shape {np.shape(x)}"
    )


def distance_transform_2d(
    f, a=(1.0, 1.0), b=(0.0, 0.0), *, return_argmax: bool = False, method: str = "auto"
):
    """Separable 2-D generalized distance transform over the last two axes.

    Computes D(y, x) = max_{y', x'} f(y', x') - ay (y - y')^2 - by (y - y')
                                              - ax (x - x')^2 - bx (x - x').

    Args:
      f: (..., H, W) float scores (finite or -inf); leading axes are independent maps.
      a: (ay, ax) quadratic coefficients > 0 (a scalar applies to both axes).
      b: (by, bx) linear coefficients (a scalar applies to both axes).
      return_argmax: also return the maximising source pixel.
      method: as in :func:`distance_transform_1d`, chosen per axis length.

    Returns:
      D (..., H, W) float32, and if ``return_argmax`` also ``(iy, ix)``, two (..., H, W)
      int32 arrays: D(y, x) = f(iy, ix) - cost(y - iy, x - ix).

    Raises:
      ValueError: for coefficients <= 0 / NaN / inf (when concrete), bad shapes or an
        unknown method.
    """
    f = _check_map(f, 2)
    ay, ax = (_check_coeff("a", c) for c in _pair("a", a))
    by, bx = (_check_coeff("b", c) for c in _pair("b", b))
    for name, c in (("ay", ay), ("ax", ax)):
        if not isinstance(c, jax.core.Tracer) and c <= 0:
            raise ValueError(f"a must be > 0, got {name} = {c}")
    g, arg_x = _transform_last(f, ax, bx, method, return_argmax)
    gt = jnp.swapaxes(g, -1, -2)
    dt, arg_y = _transform_last(gt, ay, by, method, return_argmax)
    dt = jnp.swapaxes(dt, -1, -2)
    if not return_argmax:
        return dt
    iy = jnp.swapaxes(arg_y, -1, -2)
    ix = jnp.take_along_axis(arg_x, iy, axis=-2)
    return dt, (iy, ix)
