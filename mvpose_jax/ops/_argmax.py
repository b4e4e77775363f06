"""The first index of an array's maximum (or minimum) along an axis, vectorised on XLA:CPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: up to this many entries along the axis, the search is written out as elementwise steps.
_UNROLL = 128


def _first_index(scores: jax.Array, axis: int, largest: bool) -> jax.Array:
    axis = axis % scores.ndim
    s = scores.shape[axis]
    if s > _UNROLL:
        reduce = jnp.max if largest else jnp.min
        top = reduce(scores, axis=axis, keepdims=True)
        shape = [1] * scores.ndim
        shape[axis] = s
        iota = jnp.arange(s, dtype=jnp.int32).reshape(shape)
        return jnp.min(jnp.where(scores == top, iota, s - 1), axis=axis)
    pick = jnp.maximum if largest else jnp.minimum
    row = lambda i: jax.lax.index_in_dim(scores, i, axis, keepdims=False)
    top = row(0)
    for i in range(1, s):
        top = pick(top, row(i))
    best = jnp.full(top.shape, s - 1, jnp.int32)
    for i in reversed(range(s - 1)):
        best = jnp.where(row(i) == top, jnp.int32(i), best)
    return best


def first_argmax(scores: jax.Array, axis: int = 0) -> jax.Array:
    """``jnp.argmax(scores, axis)`` for inputs without NaN (all ``-inf`` gives 0)."""
    return _first_index(scores, axis, largest=True)


def first_argmin(scores: jax.Array, axis: int = 0) -> jax.Array:
    """``jnp.argmin(scores, axis)`` for inputs without NaN (all ``+inf`` gives 0)."""
    return _first_index(scores, axis, largest=False)
