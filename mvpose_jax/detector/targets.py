"""Score-map targets, negative sampling and the detector loss (pure JAX, jittable)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.detector.model import OUTPUT_STRIDE
from mvpose_jax.skeleton import FLIP_PERM, NUM_JOINTS, TREE_EDGES

#: limb half-width (network-input pixels) of the limb-field targets when a recipe names
#: none (``config.train.limb_width``).
DEFAULT_LIMB_WIDTH = 8.0

_EDGE_PARENT = np.array([a for a, _ in TREE_EDGES], np.int32)
_EDGE_CHILD = np.array([b for _, b in TREE_EDGES], np.int32)
#: limb e of a mirrored image is limb LIMB_FLIP_PERM[e] of the original (left <-> right).
LIMB_FLIP_PERM: np.ndarray = np.array(
    [TREE_EDGES.index((int(FLIP_PERM[a]), int(FLIP_PERM[b]))) for a, b in TREE_EDGES], np.int32
)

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


def make_limb_targets(keypoints: jax.Array, out_hw: tuple[int, int], width: float = 8.0):
    """Part affinity field targets and their loss mask for one image.

    For every edge (a, b) of :data:`mvpose_jax.skeleton.TREE_EDGES` and every person whose
    joints a and b are both visible, the cells whose centre lies on the segment's limb —
    projection onto a -> b within [0, |b - a|] and distance to the line at most ``width`` —
    get the unit vector from a to b; where several persons' limbs overlap, their mean. Zero
    elsewhere.

    The mask drops the cells where the truth is unknown: for an edge of which a person has
    one joint (or none) visible while other joints of theirs are, the cells inside that
    person's keypoint box padded by ``width``.

    Args:
      keypoints: (P, J, 3) network-input pixels (u, v, vis) of up to P persons; joints with
        vis <= 0 (and padded persons) are ignored.
      out_hw: static score-map size (h, w) (cell centres as in :func:`make_targets`).
      width: half-width of a limb, network-input pixels.

    Returns:
      fields: (h, w, E, 2) float32, (x, y) per edge.
      mask: (h, w, E) float32 in {0, 1}.
    """
    if keypoints.ndim != 3 or keypoints.shape[-1] != 3:
        raise ValueError(f"make_limb_targets: keypoints must be (P, J, 3), got {keypoints.shape}")
    h, w = out_hw
    centers = _cell_centers(h, w)  # (h, w, 2)
    kp = keypoints.astype(jnp.float32)
    vis = kp[..., 2] > 0  # (P, J)
    a, b = kp[:, _EDGE_PARENT, :2], kp[:, _EDGE_CHILD, :2]  # (P, E, 2)
    both = vis[:, _EDGE_PARENT] & vis[:, _EDGE_CHILD]  # (P, E)
    seg = b - a
    length = jnp.sqrt(jnp.sum(seg * seg, -1))  # (P, E)
    unit = seg / jnp.maximum(length, 1e-6)[..., None]
    rel = centers[:, :, None, None, :] - a  # (h, w, P, E, 2)
    along = rel[..., 0] * unit[..., 0] + rel[..., 1] * unit[..., 1]
    across = jnp.abs(rel[..., 0] * unit[..., 1] - rel[..., 1] * unit[..., 0])
    on = both & (length > 0) & (along >= 0) & (along <= length) & (across <= width)
    count = jnp.sum(on, axis=2)  # (h, w, E)
    total = jnp.sum(jnp.where(on[..., None], unit, 0.0), axis=2)  # (h, w, E, 2)
    fields = total / jnp.maximum(count, 1)[..., None].astype(jnp.float32)
    big = jnp.float32(1e9)
    lo = jnp.min(jnp.where(vis[..., None], kp[..., :2], big), axis=1) - width  # (P, 2)
    hi = jnp.max(jnp.where(vis[..., None], kp[..., :2], -big), axis=1) + width
    inside = jnp.all((centers[:, :, None] >= lo) & (centers[:, :, None] <= hi), -1)  # (h, w, P)
    unknown = vis.any(-1)[:, None] & ~both  # (P, E)
    masked = jnp.any(inside[:, :, :, None] & unknown[None, None], axis=2)
    return fields, (~masked).astype(jnp.float32)


def limb_field_maps(keypoints, out_hw: tuple[int, int], width: float = 8.0) -> np.ndarray:
    """(E, 2, h, w) float32 host array of :func:`make_limb_targets`' fields (the layout of
    the detector's ``limb_fields`` output) for (P, J, 3) network-input keypoints; zeros
    for P = 0."""
    kp = np.asarray(keypoints, np.float32).reshape(-1, NUM_JOINTS, 3)
    h, w = (int(n) for n in out_hw)
    if not kp.shape[0]:
        return np.zeros((len(TREE_EDGES), 2, h, w), np.float32)
    fields, _ = make_limb_targets(jnp.asarray(kp), (h, w), float(width))
    return np.ascontiguousarray(np.transpose(np.asarray(fields, np.float32), (2, 3, 0, 1)))


def batch_limb_targets(keypoints: jax.Array, out_hw: tuple[int, int], width: float = 8.0):
    """:func:`make_limb_targets` over a batch.

    keypoints (B, P, J, 3) -> fields (B, h, w, E, 2), mask (B, h, w, E).
    """
    return jax.vmap(lambda k: make_limb_targets(k, out_hw, width))(keypoints)


def flip_limb_fields(fields):
    """Limb fields (..., w, E, 2) of the mirrored image (columns reversed).

    Left and right limbs swap (:data:`LIMB_FLIP_PERM`) and the x component negates; the
    fields of mirrored keypoints are the mirrored fields when the image width is a multiple
    of the stride (cell centres map onto cell centres).
    """
    f = jnp.flip(jnp.asarray(fields), axis=-3)[..., LIMB_FLIP_PERM, :]
    return f * jnp.asarray([-1.0, 1.0], f.dtype)


def limb_loss(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked L2 loss of limb fields: the mean over unmasked (cell, edge) pairs of the
    squared error summed over (x, y).

    Args:
      pred, target: (B, h, w, E, 2); mask: (B, h, w, E) in {0, 1}.
    """
    if pred.shape != target.shape or mask.shape != target.shape[:-1]:
        raise ValueError(
            f"limb_loss: pred {pred.shape}, target {target.shape} and mask {mask.shape} "
            "must be (B, h, w, E, 2), (B, h, w, E, 2), (B, h, w, E)"
        )
    err = jnp.sum((pred.astype(jnp.float32) - target) ** 2, -1)
    return jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)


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
    limb_targets: tuple[jax.Array, jax.Array] | None = None,
    limb_weight: float = 1.0,
) -> tuple[jax.Array, dict]:
    """Sigmoid cross-entropy over the selected cells (+ optional location refinement).

    Args:
      outputs: the model's dict (``logits`` (B, h, w, J), optional ``locref`` (B, h, w, J, 2)).
      targets: (B, h, w, J) in {0, 1}.
      locref_targets: (B, h, w, J, 2) or None.
      weights: (B, h, w, J) cells entering the part loss (from :func:`sample_negatives`).
      locref_weight: weight of the Huber location-refinement loss (on positives only).
      limb_targets: (fields (B, h, w, E, 2), mask (B, h, w, E)) from
        :func:`batch_limb_targets`, or None; used when ``outputs`` has ``limb``.
      limb_weight: weight of the masked L2 limb loss (:func:`limb_loss`).

    Returns:
      (loss, metrics) — loss is the mean cross-entropy over selected cells plus the weighted
      refinement and limb terms; metrics has ``ce``, ``locref``, ``limb`` (only with a limb
      head) and the counts ``n_pos``, ``n_sel``.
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
    metrics = {"ce": ce_mean, "locref": loc, "n_pos": n_pos, "n_sel": n_sel}
    if "limb" in outputs and limb_targets is not None:
        limb = limb_loss(outputs["limb"], *limb_targets)
        loss = loss + limb_weight * limb
        metrics["limb"] = limb
    return loss, metrics
