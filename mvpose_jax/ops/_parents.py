"""Host-side checks of a parent array, shared by the tree and the lattice kernels."""

from __future__ import annotations

import jax
import numpy as np


def parent_array(parents, num_nodes: int | None = None) -> np.ndarray:
    """A parent array as (N,) int64 after the checks every tree and forest needs.

    Args:
      parents: host sequence or numpy array of N ints; ``parents[c]`` is the parent of node
        ``c``, -1 for a root.
      num_nodes: if given, the required length N.

    Raises:
      ValueError: if ``parents`` is a traced value, not a non-empty 1-D integer sequence,
        has the wrong length, entries outside [-1, N) or a self-loop.
    """
    if isinstance(parents, jax.core.Tracer):
        raise ValueError(
            "parents must be a host (concrete) sequence of ints, not a traced array; "
            "close over it (functools.partial) instead of passing it through jit/vmap"
        )
    p = np.asarray(parents)
    if p.ndim != 1:
        raise ValueError(f"parents must be 1-D, got shape {p.shape}")
    if p.size == 0:
        raise ValueError("parents must have at least one node")
    if not (np.issubdtype(p.dtype, np.integer) or np.all(np.equal(np.mod(p, 1), 0))):
        raise ValueError(f"parents must be integers, got dtype {p.dtype}")
    p = p.astype(np.int64)
    n = p.shape[0]
    if num_nodes is not None and n != num_nodes:
        raise ValueError(f"parents has {n} entries but the unaries have {num_nodes} nodes")
    if np.any((p < -1) | (p >= n)):
        raise ValueError(f"parents entries must lie in [-1, {n}), got {p.tolist()}")
    if np.any(p == np.arange(n)):
        raise ValueError(f"parents has a self-loop (parents[c] == c): {p.tolist()}")
    return p
