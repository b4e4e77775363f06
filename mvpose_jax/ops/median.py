"""Masked median filter for depth images (missing readings are 0 and are ignored)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.ops._tracing import count_trace

__all__ = ["masked_median_filter"]


def _batcher_pairs(n: int) -> list[tuple[int, int]]:
    """Comparator (lo, hi) pairs of Batcher's odd-even merge sort for n = 2^m wires."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return pairs


@functools.cache
def _network(count: int, ranks: int) -> tuple[tuple[tuple[int, int], ...], tuple[int, ...]]:
    """A sorting network on ``count`` real wires whose first ``ranks`` outputs are sorted.

    Wires >= count of the power-of-two network hold +max sentinels; comparators that touch
    them are resolved statically (a sentinel always ends up on the high side). Returns
    the comparators on real wire ids and the real wire id holding each output rank.
    """
    n = 1
    while n < count:
        n *= 2
    # wire position -> real wire id, or None for a sentinel
    at: list[int | None] = list(range(count)) + [None] * (n - count)
    ops: list[tuple[int, int, int, int]] = []  # (in_lo, in_hi, out_lo, out_hi) wire ids
    next_id = count
    for lo, hi in _batcher_pairs(n):
        a, b = at[lo], at[hi]
        if a is None and b is None:
            continue
        if b is None:
            continue
        if a is None:
            at[lo], at[hi] = b, None
            continue
        ops.append((a, b, next_id, next_id + 1))
        at[lo], at[hi] = next_id, next_id + 1
        next_id += 2
    outputs = at[:ranks]
    # Prune comparators whose results never reach the wanted outputs.
    needed = {w for w in outputs if w is not None}
    kept = []
    for a, b, olo, ohi in reversed(ops):
        if olo in needed or ohi in needed:
            kept.append((a, b, olo, ohi))
            needed.update((a, b))
    kept.reverse()
    return tuple(kept), tuple(outputs)


def _float_keys(x: jax.Array) -> jax.Array:
    """Order-preserving int32 keys of float32 values (an involution on the bit patterns):
    for non-NaN a, b: a < b  <=>  key(a) < key(b), and -0.0 sorts just below +0.0."""
    i = jax.lax.bitcast_convert_type(x, jnp.int32)
    return i ^ ((i >> 31) & jnp.int32(0x7FFFFFFF))


def _from_float_keys(k: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(k ^ ((k >> 31) & jnp.int32(0x7FFFFFFF)), jnp.float32)


def _median_network(values, valid, *, size: int):
    """Lower median of the valid entries of every window; (medians, valid counts)."""
    *lead, h, w = values.shape
    r = size // 2
    dtype = values.dtype
    if jnp.issubdtype(dtype, jnp.floating):
        missing_fill = jnp.asarray(jnp.inf, dtype)
    else:
        missing_fill = jnp.asarray(jnp.iinfo(dtype).max, dtype)
    padded = jnp.pad(values, [(0, 0)] * len(lead) + [(r, r), (r, r)])
    padded_valid = jnp.pad(valid, [(0, 0)] * len(lead) + [(r, r), (r, r)])
    wires = {}
    count = jnp.zeros(values.shape, jnp.int32)
    k = 0
    for dy in range(size):
        for dx in range(size):
            win = padded[..., dy : dy + h, dx : dx + w]
            ok = padded_valid[..., dy : dy + h, dx : dx + w]
            wires[k] = jnp.where(ok, win, missing_fill)
            count = count + ok.astype(jnp.int32)
            k += 1
    ranks = (size * size - 1) // 2 + 1
    ops, outputs = _network(size * size, ranks)
    for a, b, olo, ohi in ops:
        x, y = wires[a], wires[b]
        wires[olo] = jnp.minimum(x, y)
        wires[ohi] = jnp.maximum(x, y)
    rank = jnp.maximum(count - 1, 0) // 2
    out = jnp.zeros(values.shape, dtype)
    for i, wire in enumerate(outputs):
        out = jnp.where(rank == i, wires[wire], out)
    return out, count


def _median_impl(depth, *, size: int):
    count_trace("masked_median_filter")
    valid = depth != 0
    if depth.dtype == jnp.float32:
        # The network runs on order-preserving int32 keys of the floats: integer min / max
        # are single instructions, float ones carry NaN handling (slower on CPU).
        # Exact for every non-NaN float (NaN input is refused by the caller).
        keys, count = _median_network(_float_keys(depth), valid, size=size)
        return jnp.where(count > 0, _from_float_keys(keys), jnp.float32(0))
    out, count = _median_network(depth, valid, size=size)
    return jnp.where(count > 0, out, jnp.zeros((), depth.dtype))


_median = jax.jit(_median_impl, static_argnames=("size",))


def masked_median_filter(depth, size: int = 7):
    """Median filter that ignores missing readings (0) in each ``size x size`` window.

    Args:
      depth: (H, W) or (..., H, W) depth map, uint16 / integer or float (e.g.
        millimetres), 0 where the sensor gave no reading.
      size: odd window side length >= 1 (7 gives the 7 x 7 filter).

    Returns:
      Same shape and dtype as ``depth``: the lower median r_{(c-1)//2} of the c valid
      readings in each window (pixels outside the image count as missing), 0 where the
      window has no valid reading.

    Raises:
      ValueError: for an even or non-positive ``size``, fewer than 2 dims, a boolean or
        complex dtype, or NaN-capable float input containing NaN (checked when concrete).
    """
    if (
        not isinstance(size, (int, np.integer))
        or isinstance(size, bool)
        or size < 1
        or size % 2 == 0
    ):
        raise ValueError(f"size must be an odd int >= 1, got {size!r}")
    depth = jnp.asarray(depth)
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {depth.shape}")
    if depth.dtype == jnp.bool_ or not (
        jnp.issubdtype(depth.dtype, jnp.integer) or jnp.issubdtype(depth.dtype, jnp.floating)
    ):
        raise ValueError(f"depth must be an integer or float array, got dtype {depth.dtype}")
    if jnp.issubdtype(depth.dtype, jnp.floating) and not isinstance(depth, jax.core.Tracer):
        if bool(jnp.isnan(depth).any()):
            raise ValueError("depth contains NaN; mark missing readings with 0")
    return _median(depth, size=int(size))
