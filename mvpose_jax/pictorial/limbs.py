"""The appearance pairwise term: limb-field line integrals between candidate pairs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.pictorial.candidates import Candidates
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.skeleton import NUM_JOINTS, TREE_EDGES

NUM_LIMBS = len(TREE_EDGES)
_EDGE_PARENT = np.array([a for a, _ in TREE_EDGES], np.int32)
_EDGE_CHILD = np.array([b for _, b in TREE_EDGES], np.int32)


def sample_positions(num_samples: int) -> np.ndarray:
    """(N,) fractions along a segment at which the field is read: the midpoints of N equal
    pieces (neither end, where the fields of neighbouring limbs meet)."""
    return (np.arange(num_samples, dtype=np.float32) + 0.5) / np.float32(num_samples)


def _bilinear(fields: jax.Array, cells: jax.Array) -> jax.Array:
    """Fields (E, 2, h, w) read at fractional cells (E, ..., 2) as (c, r) -> (E, ..., 2).

    Cells outside the map read the nearest border cell. Every cell's four bilinear corners
    are packed beside it first (shifted slices, the last row and column repeated), so each
    point costs one gather of 8 values instead of four of 2: the same products and sums
    as reading the corners one by one, in half the time on CPU.
    """
    e, _, h, w = fields.shape
    f = jnp.transpose(fields, (0, 2, 3, 1))  # (E, h, w, 2)
    right = jnp.concatenate([f[:, :, 1:], f[:, :, -1:]], axis=2)  # cell (r, c + 1)
    below = jnp.concatenate([f[:, 1:], f[:, -1:]], axis=1)  # (r + 1, c)
    diag = jnp.concatenate([right[:, 1:], right[:, -1:]], axis=1)  # (r + 1, c + 1)
    packed = jnp.concatenate([f, right, below, diag], axis=-1).reshape(e, h * w, 8)
    x = jnp.clip(cells[..., 0], 0.0, w - 1.0)
    y = jnp.clip(cells[..., 1], 0.0, h - 1.0)
    x0 = jnp.floor(x).astype(jnp.int32)
    y0 = jnp.floor(y).astype(jnp.int32)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    lead = (e,) + (1,) * (cells.ndim - 2)
    corners = packed[jnp.arange(e).reshape(lead), y0 * w + x0]  # (E, ..., 8)
    top = corners[..., 0:2] * (1 - fx) + corners[..., 2:4] * fx
    bottom = corners[..., 4:6] * (1 - fx) + corners[..., 6:8] * fx
    return top * (1 - fy) + bottom * fy


def limb_scores(fields: jax.Array, cand: Candidates, config: PSConfig) -> jax.Array:
    """Line integral of the limb field along every (parent, child) candidate segment.

    For edge (p, c) of :data:`mvpose_jax.skeleton.TREE_EDGES` and candidates kp of p and kc
    of c, the mean over ``config.limb_samples`` points of the segment
    (:func:`sample_positions`) of the dot product between the field (bilinear on the score
    cells) and the segment's unit direction; 0 for a segment of zero length. In [-1, 1]
    for fields of unit length.

    Args:
      fields: (E, 2, h, w) float32 limb fields (x, y) on the score maps' cells (the
        detector's ``predict_outputs(...)["limb_fields"]`` of one view), E = 9 edges.
      cand: candidates (J, K) in original-image pixels.
      config: the geometry of the maps (stride, offset, input_scale) and ``limb_samples``.

    Returns:
      (J, K, K) float32 table ``[child, k_parent, k_child]``, the root's row 0 (rows
      indexed by the child joint, as the parameters).
    """
    if fields.ndim != 4 or fields.shape[:2] != (NUM_LIMBS, 2):
        raise ValueError(f"limb_scores: fields must be ({NUM_LIMBS}, 2, h, w), got {fields.shape}")
    fields = fields.astype(jnp.float32)
    uv = cand.uv.astype(jnp.float32)
    a = uv[_EDGE_PARENT][:, :, None, :]  # (E, Kp, 1, 2)
    b = uv[_EDGE_CHILD][:, None, :, :]  # (E, 1, Kc, 2)
    seg = b - a  # (E, Kp, Kc, 2)
    norm = jnp.sqrt(seg[..., 0] * seg[..., 0] + seg[..., 1] * seg[..., 1])
    unit = jnp.where(norm[..., None] > 1e-6, seg / jnp.maximum(norm, 1e-6)[..., None], 0.0)
    t = jnp.asarray(sample_positions(config.limb_samples))[:, None]  # (N, 1)
    pts = a[:, :, :, None, :] + t * seg[:, :, :, None, :]  # (E, Kp, Kc, N, 2)
    cells = (pts * config.input_scale - config.offset) / config.stride
    f = _bilinear(fields, cells)  # (E, Kp, Kc, N, 2)
    dots = f[..., 0] * unit[..., None, 0] + f[..., 1] * unit[..., None, 1]
    score = jnp.mean(dots, axis=-1)  # (E, Kp, Kc)
    k = uv.shape[1]
    return jnp.zeros((NUM_JOINTS, k, k), jnp.float32).at[_EDGE_CHILD].set(score)


_limb_scores_jit = jax.jit(limb_scores, static_argnames=("config",))
