"""Label cubes: k x k x k grids of 3-D displacements around a point, evaluated in one call."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["cube_offsets", "evaluate_labels"]


def cube_offsets(k: int, step: float) -> jax.Array:
    """Offsets of a cube with k samples per axis spaced by ``step``, centred on 0.

    Axis values are ``(i - (k - 1) / 2) * step`` for i = 0..k-1 (for even k the cube has
    no sample at 0). Label l = (i * k + j) * k + m has offset (x_i, y_j, z_m), i.e. x
    varies slowest; the centre label of an odd cube is (k^3 - 1) / 2.

    Args:
      k: samples per axis, int >= 1.
      step: spacing > 0 (e.g. millimetres).

    Returns:
      (k**3, 3) float32 offsets.

    Raises:
      ValueError: for k < 1 / not an int, or step <= 0 / not finite.
    """
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise ValueError(f"k must be an int >= 1, got {k!r}")
    if not isinstance(step, (numbers.Real, np.floating, np.integer)) or isinstance(step, bool):
        raise ValueError(f"step must be a real number, got {step!r}")
    if not math.isfinite(float(step)) or float(step) <= 0:
        raise ValueError(f"step must be finite and > 0, got {step}")
    axis = (np.arange(k, dtype=np.float64) - (k - 1) / 2.0) * float(step)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return jnp.asarray(grid, jnp.float32)


def evaluate_labels(fn: Callable[[jax.Array], jax.Array], centers, offsets) -> jax.Array:
    """Evaluates ``fn`` at every label of every joint in one vectorised call.

    Args:
      fn: maps points (J, L, 3) to scores (J, L); called exactly once (on all displaced
        points), so it should be written for arbitrary leading axes or for (J, L, 3).
      centers: (J, 3) joint positions.
      offsets: (L, 3) label offsets shared by all joints (e.g. :func:`cube_offsets`), or
        (J, L, 3) per-joint offsets.

    Returns:
      (J, L) ``fn(centers[:, None, :] + offsets)``.

    Raises:
      ValueError: on bad shapes of centers / offsets or of fn's output.
    """
    centers = jnp.asarray(centers)
    offsets = jnp.asarray(offsets)
    if centers.ndim != 2 or centers.shape[-1] != 3:
        raise ValueError(f"centers must have shape (J, 3), got {centers.shape}")
    j = centers.shape[0]
    if offsets.ndim == 2 and offsets.shape[-1] == 3:
        points = centers[:, None, :] + offsets[None, :, :]
    elif offsets.ndim == 3 and offsets.shape[0] == j and offsets.shape[-1] == 3:
        points = centers[:, None, :] + offsets
    else:
        raise ValueError(
            f"offsets must have shape (L, 3) or (J, L, 3) with J = {j}, got {offsets.shape}"
        )
    out = jnp.asarray(fn(points))
    if out.shape != points.shape[:2]:
        raise ValueError(
            f"fn must map points {points.shape} to scores {points.shape[:2]}, got {out.shape}"
        )
    return out
