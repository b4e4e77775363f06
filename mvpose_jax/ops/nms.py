"""Greedy non-maximum suppression as a fixed point (vectorised, exact)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["greedy_suppression"]


def greedy_suppression(ok: jax.Array, conflict: jax.Array) -> jax.Array:
    """Greedy suppression of items given in rank order (best first), batched.

    Item i is kept when it is ``ok`` and no kept item ranked before it conflicts with it.
    That keep vector is the unique solution of
    ``keep_i = ok_i & ~any_{j < i}(keep_j & conflict_ij)``: iterating the map from
    ``keep = ok`` makes items 0..t final after t + 1 steps, so a ``while_loop`` until
    nothing changes returns it exactly, typically after a few vectorised steps instead of
    one sequential step per item.

    Args:
      ok: (..., R) bool, items in rank order.
      conflict: (..., R, R) bool, ``conflict[..., i, j]``: item j suppresses item i when
        kept (only j < i is read).

    Returns:
      (..., R) bool kept.
    """
    r = ok.shape[-1]
    if conflict.shape[-2:] != (r, r):
        raise ValueError(
            f"greedy_suppression: conflict must end in ({r}, {r}), got {conflict.shape}"
        )
    earlier = jnp.arange(r)[None, :] < jnp.arange(r)[:, None]
    conflict = conflict & earlier

    def step(keep):
        return ok & ~jnp.any(conflict & keep[..., None, :], axis=-1)

    def cond(state):
        keep, prev = state
        return jnp.any(keep != prev)

    keep, _ = jax.lax.while_loop(cond, lambda st: (step(st[0]), st[0]), (step(ok), ok))
    return keep
