"""Generalized distance transforms (Felzenszwalb & Huttenlocher) for max-product scores."""

from __future__ import annotations

import functools
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mvpose_jax.ops._tracing import count_trace

__all__ = [
    "DENSE_MAX_LENGTH",
    "HYBRID_MIN_LENGTH",
    "HYBRID_WINDOWS",
    "distance_transform_1d",
    "distance_transform_2d",
]

#: the hybrid method falls back to the dense method (not the envelope) for lines up to
#: this length when no argmax is requested.
DENSE_MAX_LENGTH = 1024

#: ``method="auto"`` uses the hybrid method for lines at least this long.
HYBRID_MIN_LENGTH = 48

#: half-widths of the hybrid method's windows of candidate sources, tried in turn.
HYBRID_WINDOWS = (24, 64)

#: the hybrid method's sparse branch sizes (finite entries per line).
_SPARSE_SIZES = (8, 24, 64)

_METHODS = ("auto", "dense", "envelope", "hybrid")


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


def _keep_better(best, arg, val, cand):
    """Running max of scores with their source; ties keep the earlier candidate."""
    if best is None:
        return val, cand
    better = val > best
    return jnp.where(better, val, best), jnp.where(better, cand, arg)


def _window_lines(f, a, b, axis: int, half: int):
    """Best source within ``half`` positions of every p along ``axis``."""
    n = f.shape[axis]
    pad = [(0, 0)] * f.ndim
    pad[axis] = (half, half)
    f_pad = jnp.pad(f, pad, constant_values=-jnp.inf)
    p = lax.broadcasted_iota(jnp.int32, f.shape, axis)
    best = arg = None
    for d in range(-half, half + 1):  # source q = p + d, so p - q = -d
        src = lax.slice_in_dim(f_pad, half + d, half + d + n, axis=axis)
        dist = jnp.float32(-d)
        best, arg = _keep_better(best, arg, src - (a * dist * dist + b * dist), p + d)
    return best, arg


def _window_certified(f, best, a, b, axis: int, half: int):
    """True when no source outside the window of half-width ``half`` can beat ``best``.

    A source q with |p - q| > half scores at most max(f) - c_out on its line,
    c_out being the least cost a(p - q)^2 + b(p - q) over such offsets (at the window edge
    or at the integer offsets next to the vertex -b / (2a), whichever lie outside). The
    margin 2^-16 (|max f| + |best| + |c_out|) is far above the float32 rounding of the
    scores, so a certified window maximum equals the maximum over the whole line.
    """
    m = jnp.max(f, axis=axis, keepdims=True)
    vertex = -b / (2.0 * a)
    edge = jnp.float32(half + 1)
    lo, hi = jnp.floor(vertex), jnp.ceil(vertex)
    offsets = jnp.stack(
        [
            jnp.maximum(edge, lo),
            jnp.maximum(edge, hi),
            jnp.minimum(-edge, lo),
            jnp.minimum(-edge, hi),
        ]
    )
    c_out = jnp.min(a * offsets * offsets + b * offsets)
    margin = 2.0**-16 * (jnp.abs(m) + jnp.abs(best) + jnp.abs(c_out))
    return jnp.all((m == -jnp.inf) | (best >= m - c_out + margin))


def _sparse_lines(f, a, b, axis: int, k: int):
    """Exact transform along ``axis`` when no line has more than k finite entries."""
    n = f.shape[axis]
    q = lax.broadcasted_iota(jnp.int32, f.shape, axis)
    # next_fin[i] = first finite index >= i (n when none); two n entries pad the end.
    next_fin = lax.associative_scan(
        jnp.minimum, jnp.where(f > -jnp.inf, q, n), axis=axis, reverse=True
    )
    end_shape = list(f.shape)
    end_shape[axis] = 2
    next_fin = jnp.concatenate([next_fin, jnp.full(end_shape, n, jnp.int32)], axis=axis)
    end_shape[axis] = 1
    f_pad = jnp.concatenate([f, jnp.full(end_shape, -jnp.inf, f.dtype)], axis=axis)

    def chase(cur, _):
        # The scan materialises the k sources, so the gathers are not re-run per pixel.
        val = jnp.take_along_axis(f_pad, cur, axis=axis)
        nxt = jnp.take_along_axis(next_fin, jnp.minimum(cur + 1, n + 1), axis=axis)
        return nxt, (cur, val)

    first = lax.slice_in_dim(next_fin, 0, 1, axis=axis)
    _, (src, vals) = lax.scan(chase, first, None, length=k)
    p = q.astype(jnp.float32)
    best = arg = None
    for i in range(k):
        dist = p - src[i].astype(jnp.float32)
        best, arg = _keep_better(best, arg, vals[i] - (a * dist * dist + b * dist), src[i])
    return best, jnp.broadcast_to(arg, f.shape)


def _fallback_lines(f, a, b, axis: int, return_argmax: bool):
    """Dense (short lines, no argmax) or envelope transform along ``axis``."""
    moved = jnp.moveaxis(f, axis, -1)
    n = moved.shape[-1]
    lines = moved.reshape(-1, n)
    if n <= DENSE_MAX_LENGTH and not return_argmax:
        val, arg = _dense_lines(lines, a, b, False)
    else:
        arg = _envelope_lines(lines, a, b)
        val = _value_at(lines, arg, a, b)
        arg = jnp.moveaxis(arg.reshape(moved.shape), -1, axis)
    val = jnp.moveaxis(val.reshape(moved.shape), -1, axis)
    return (val, arg) if return_argmax else (val,)


def _hybrid_impl(f, a, b, *, axis: int, return_argmax: bool):
    count_trace("distance_transform_hybrid")
    f = f.astype(jnp.float32)
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    axis = axis % f.ndim

    def pack(best, arg):
        return (best, arg) if return_argmax else (best,)

    def sparse(k):
        return lambda g: pack(*_sparse_lines(g, a, b, axis, k))

    n = f.shape[axis]
    # Static per length: a sparse size above n / 2 or a window as wide as the line costs
    # more than the branch after it.
    sizes = [k for k in _SPARSE_SIZES if 2 * k <= n]
    windows = tuple(h for h in HYBRID_WINDOWS if h < n - 1)

    def windowed(g, halves=windows):
        if not halves:
            return _fallback_lines(g, a, b, axis, return_argmax)
        best, arg = _window_lines(g, a, b, axis, halves[0])
        return lax.cond(
            _window_certified(g, best, a, b, axis, halves[0]),
            lambda: pack(best, arg),
            lambda: windowed(g, halves[1:]),
        )

    most = jnp.max(jnp.sum(f > -jnp.inf, axis=axis))
    branch = jnp.sum(most > jnp.asarray(sizes, jnp.int32))
    out = lax.switch(branch, [sparse(k) for k in sizes] + [windowed], f)
    val = jnp.where(jnp.any(f > -jnp.inf, axis=axis, keepdims=True), out[0], -jnp.inf)
    if not return_argmax:
        return val, None
    return val, jnp.where(val > -jnp.inf, out[1], 0).astype(jnp.int32)


_hybrid = jax.jit(_hybrid_impl, static_argnames=("axis", "return_argmax"))


@functools.cache
def _hybrid_values(axis: int):
    """The hybrid's values along ``axis`` (< 0) as f(f, a, b), with the vmap rule and the
    gradient described in docs/kernels.md (``ops/dt.py``)."""

    def plain(f, a, b):
        return _hybrid(f, a, b, axis=axis, return_argmax=False)[0]

    batched = jax.custom_batching.custom_vmap(plain)

    @batched.def_vmap
    def _rule(axis_size, in_batched, f, a, b):
        _, a_b, b_b = in_batched
        if a_b or b_b:
            axes = tuple(0 if x else None for x in in_batched)
            return jax.vmap(plain, in_axes=axes)(f, a, b), True
        return batched(f, a, b), True  # the mapped axis leads f: one more map axis

    @jax.custom_vjp
    def values(f, a, b):
        return batched(f, a, b)

    def fwd(f, a, b):
        val, arg = _hybrid(f, a, b, axis=axis, return_argmax=True)
        return val, (f, val, arg, a, b)

    def bwd(res, g):
        f, val, arg, a, b = res
        g = jnp.where(val > -jnp.inf, g, 0.0)
        n = f.shape[axis]
        gm, am = jnp.moveaxis(g, axis, -1), jnp.moveaxis(arg, axis, -1)
        lines = gm.reshape(-1, n)
        rows = jnp.arange(lines.shape[0])[:, None]
        df = jnp.zeros_like(lines).at[rows, am.reshape(-1, n)].add(lines)
        df = jnp.moveaxis(df.reshape(gm.shape), -1, axis)
        d = (jnp.arange(n, dtype=jnp.float32) - am).astype(jnp.float32)  # p - q
        da = -jnp.sum(gm * d * d)
        db = -jnp.sum(gm * d)
        return df.astype(f.dtype), da.astype(a.dtype), db.astype(b.dtype)

    values.defvjp(fwd, bwd)
    return values


def _resolve_method(method: str, n: int, return_argmax: bool) -> str:
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "auto":
        if n >= HYBRID_MIN_LENGTH:
            return "hybrid"
        # A dense argmax is a variadic reduction that XLA's CPU backend does not
        # vectorise (far slower than the dense max; docs/kernels.md), so argmaxes use the envelope.
        return "envelope" if return_argmax else "dense"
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


def _transform_axis(f, a, b, method: str, return_argmax: bool, axis: int):
    """Transform along ``axis`` (-1 or -2) of f with the method resolved for its length."""
    n = f.shape[axis]
    method = _resolve_method(method, n, return_argmax)
    if method == "hybrid" and not return_argmax:
        f = jnp.asarray(f, jnp.float32)
        a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
        return _hybrid_values(axis)(f, a, b), None
    if method == "hybrid":
        return _hybrid(f, a, b, axis=axis, return_argmax=return_argmax)
    moved = jnp.swapaxes(f, axis, -1)
    val, arg = _lines(moved.reshape(-1, n), a, b, method=method, return_argmax=return_argmax)
    val = jnp.swapaxes(val.reshape(moved.shape), axis, -1)
    return val, (None if arg is None else jnp.swapaxes(arg.reshape(moved.shape), axis, -1))


def distance_transform_1d(f, a, b, *, return_argmax: bool = False, method: str = "auto"):
    """1-D generalized distance transform along the last axis.

    Computes D(p) = max_q f(q) - a (p - q)^2 - b (p - q) for every line of ``f``.

    Args:
      f: (..., n) float scores (finite or -inf); leading axes are independent lines.
      a: scalar > 0, quadratic coefficient (per squared index step).
      b: scalar, linear coefficient (a preferred displacement p - q = -b / (2a)).
      return_argmax: also return the maximising source index q for every p.
      method: ``"auto"`` (hybrid for lines of at least ``HYBRID_MIN_LENGTH``; below
        that dense without argmax, envelope with it), ``"dense"``, ``"envelope"`` or
        ``"hybrid"``. All are exact on integer-valued inputs; on general floats the
        envelope may pick a source whose score is within float32 rounding (~1e-6
        relative) of the best one. Under ``jax.vmap`` of this function the hybrid's
        run-time branches become selects that evaluate every branch: still exact, but
        slower; batching through the leading axes of ``f`` keeps one branch per call.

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
    val, arg = _transform_axis(f, a, b, method, return_argmax, -1)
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
    # Columns first: the hybrid's sparse branch scans along the major axis, which XLA:CPU
    # does several times faster than along the minor one.
    g, arg_y = _transform_axis(f, ay, by, method, return_argmax, -2)
    dt, ix = _transform_axis(g, ax, bx, method, return_argmax, -1)
    if not return_argmax:
        return dt
    iy = jnp.take_along_axis(arg_y, ix, axis=-1)
    return dt, (iy, ix)
