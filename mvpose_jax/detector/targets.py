"""Score-map targets, negative sampling and the detector loss (pure JAX, jittable)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.detector.model import OUTPUT_STRIDE

#: location-refinement offsets are regressed in units of this many pixels (DeeperCut's value).
LOCREF_STDEV = 7.2801


def _cell_centers(h: int, w: int) -> jax.Array:
    """(h, w, 2) network-input pixel (u, v) of every cell centre."""
    r = jnp.arange(h, dtype=jnp.float32) * OUTPUT_STRIDE + CELL_OFFSET
    c = jnp.arange(w, dtype=jnp.float32) * OUTPUT_STRIDE + CELL_OFFSET
    return jnp.stack(jnp.broadcast_arrays(c[None, :], r[:, None]), -1)


def make_targets(keypoints: jax.Array, out_hw: tuple[int, int], radius: float = 15.0):
    """Binary part targets and location-refinement targets for one image.

    Args:
      keypoints: (P, J, 3) network-input pixels (u, v, vis) of up to P persons; joints with
        vis <= 0 (and padded persons) are ignored.
      out_hw: static score-map size (h, w).
      radius: positive radius in network-input pixels.

    Returns:
      targets: (h, w, J) float32 in {0, 1}.
      locref: (h, w, J, 2) float32, (du, dv) / LOCREF_STDEV from the cell centre to the
        nearest annotated joint (meaningful where targets == 1).
    """
    if keypoints.ndim != 3 or keypoints.shape[-1] != 3:
        raise ValueError(f"make_targets: keypoints must be (P, J, 3), got {keypoints.shape}")
    h, w = out_hw
    centers = _cell_centers(h, w)  # (h, w, 2)
    kp = keypoints.astype(jnp.float32)
    diff = kp[None, None, :, :, :2] - centers[:, :, None, None, :]  # (h, w, P, J, 2)
    d2 = jnp.sum(diff**2, -1)
    valid = kp[None, None, :, :, 2] > 0
    d2 = jnp.where(valid, d2, jnp.inf)
    targets = jnp.any(d2 <= radius**2, axis=2).astype(jnp.float32)
    nearest = jnp.argmin(d2, axis=2)  # (h, w, J)
    off = jnp.take_along_axis(diff, nearest[:, :, None, :, None], axis=2)[:, :, 0]
    return targets, off / LOCREF_STDEV


def batch_targets(keypoints: jax.Array, out_hw: tuple[int, int], radius: float = 15.0):
    """:func:`make_targets` over a batch.

    keypoints (B, P, J, 3) -> targets (B, h, w, J), locref (B, h, w, J, 2).
    """
    return jax.vmap(lambda k: make_targets(k, out_hw, radius))(keypoints)


def sample_negatives(key: jax.Array, targets: jax.Array, neg_ratio: float = 3.0) -> jax.Array:
    """Selects the cells that enter the loss: every positive plus sampled negatives.

    Per image and part, ``min(floor(neg_ratio * n_pos), n_neg)`` negatives are drawn uniformly
    without replacement.

    Args:
      key: a jax.random key.
      targets: (B, h, w, J) in {0, 1}.
      neg_ratio: negatives per positive.

    Returns:
      (B, h, w, J) float32 weights in {0, 1}.
    """
    if targets.ndim != 4:
        raise ValueError(f"sample_negatives: targets must be (B, h, w, J), got {targets.shape}")
    b, h, w, j = targets.shape
    t = jnp.transpose(targets, (0, 3, 1, 2)).reshape(b, j, h * w) > 0.5
    u = jax.random.uniform(key, t.shape)
    u = jnp.where(t, jnp.inf, u)
    n_pos = jnp.sum(t, -1)
    n_neg = h * w - n_pos
    k = jnp.minimum(jnp.floor(neg_ratio * n_pos).astype(jnp.int32), n_neg)
    # rank of every negative among the negatives of its (image, part) by its random key
    rank = jnp.argsort(jnp.argsort(u, axis=-1), axis=-1)
    keep = (~t) & (rank < k[..., None])
    weights = (t | keep).astype(jnp.float32)
    return jnp.transpose(weights.reshape(b, j, h, w), (0, 2, 3, 1))


def detector_loss(
    outputs: dict,
    targets: jax.Array,
    locref_targets: jax.Array | None,
    weights: jax.Array,
    locref_weight: float = 0.05,
) -> tuple[jax.Array, dict]:
    """Sigmoid cross-entropy over the selected cells (+ optional location refinement).

    Args:
      outputs: the model's dict (``logits`` (B, h, w, J), optional ``locref`` (B, h, w, J, 2)).
      targets: (B, h, w, J) in {0, 1}.
      locref_targets: (B, h, w, J, 2) or None.
      weights: (B, h, w, J) cells entering the part loss (from :func:`sample_negatives`).
      locref_weight: weight of the Huber location-refinement loss (on positives only).

    Returns:
      (loss, metrics) — loss is the mean cross-entropy over selected cells plus the weighted
      refinement term; metrics has ``ce``, ``locref`` and the counts ``n_pos``, ``n_sel``.
    """
    logits = outputs["logits"].astype(jnp.float32)
    if logits.shape != targets.shape or weights.shape != targets.shape:
        raise ValueError(
            f"detector_loss: logits {logits.shape}, targets {targets.shape} and "
            f"weights {weights.shape} must match"
        )
    ce = optax.sigmoid_binary_cross_entropy(logits, targets)
    n_sel = jnp.sum(weights)
    ce_mean = jnp.sum(ce * weights) / jnp.maximum(n_sel, 1.0)
    n_pos = jnp.sum(targets)
    loss = ce_mean
    loc = jnp.zeros((), jnp.float32)
    if "locref" in outputs and locref_targets is not None:
        hub = optax.huber_loss(outputs["locref"].astype(jnp.float32), locref_targets).sum(-1)
        loc = jnp.sum(hub * targets) / jnp.maximum(n_pos, 1.0)
        loss = loss + locref_weight * loc
    return loss, {"ce": ce_mean, "locref": loc, "n_pos": n_pos, "n_sel": n_sel}
