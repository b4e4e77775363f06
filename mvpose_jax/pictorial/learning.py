"""Structured-SVM learning of the pictorial-structures weights through exact inference."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvpose_jax.ops.tree import tree_max_product
from mvpose_jax.pictorial.candidates import (
    Candidates,
    concat_candidates,
    extract_candidates,
    points_as_candidates,
    with_virtual,
)
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pictorial.limbs import limb_scores
from mvpose_jax.pictorial.model import PSParams, appearance, potentials
from mvpose_jax.pictorial.training_views import (
    TrainView,
    assign_types,
    fit_mixtures,
    initial_params,
    part_lengths,
    stack_cameras,
    views_have_limb_fields,
)
from mvpose_jax.skeleton import HEAD, NECK, NUM_JOINTS, PARENTS, ROOT

# The training views and the initialisation live in .training_views; they are part of this
# module's interface too.
__all__ = [
    "NEIGHBOURS",
    "Examples",
    "TrainView",
    "assign_types",
    "build_examples",
    "fit",
    "fit_mixtures",
    "initial_params",
    "loss_terms",
    "margins",
    "negative_roots",
    "part_lengths",
    "positive_coverage",
    "positive_terms",
    "views_have_limb_fields",
]

_PARENTS = tuple(int(p) for p in PARENTS)
# How the structured hinge treats other annotated people's candidates (build_examples).
NEIGHBOURS = ("excluded", "rooted")


# ----------------------------------------------------------------------------- examples


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Examples:
    """Stacked training examples (leading axis N).

    Attributes:
      cand: Candidates with K + 1 slots (slot K = the ground truth for positives).
      gt_mask: (N, J, S) bool, states of the ground-truth configuration (latent parts free).
      aug_mask: (N, J, S) bool, states allowed in loss-augmented inference.
      delta: (N, J, S) float, the loss of each state.
      weight: (N,) float, 1 for a real example, 0 for padding.
      limb: (N, J, K', K') limb-field line integrals between the candidates (K' slots as
        ``cand``), or None when the views have no limb fields.
      rooted_mask: (N, J, S) bool, the states of a second loss-augmented decode whose root
        is the person's own (a zero-loss root state) and whose other joints may take any
        candidate, other people's included; None when that decode is off.
    """

    cand: Candidates
    gt_mask: jax.Array
    aug_mask: jax.Array
    delta: jax.Array
    weight: jax.Array
    limb: jax.Array | None = None
    rooted_mask: jax.Array | None = None


def _radius(kp: np.ndarray, radius_frac: float, min_radius_px: float) -> float:
    if kp[HEAD, 2] > 0 and kp[NECK, 2] > 0:
        return max(min_radius_px, radius_frac * float(np.linalg.norm(kp[HEAD, :2] - kp[NECK, :2])))
    return 2.0 * min_radius_px


_extract = jax.jit(
    jax.vmap(extract_candidates, in_axes=(0, 0, 0, None)), static_argnames=("config",)
)
_virtual = jax.jit(jax.vmap(with_virtual, in_axes=(0, None, None)), static_argnames=("config",))
_points = jax.jit(
    jax.vmap(points_as_candidates, in_axes=(0, 0, 0, 0, 0, None)), static_argnames=("config",)
)
_limbs = jax.jit(jax.vmap(limb_scores, in_axes=(0, 0, None)), static_argnames=("config",))


def _positive_masks(
    kps,
    types,
    full,
    views,
    pv,
    k: int,
    m: int,
    radius_frac,
    min_radius_px,
    latent: bool = True,
    occluded_latent: bool = False,
):
    """(gt_mask, aug_mask, rooted_mask, delta), each (n, J, K + 1, m), of the positive
    examples.

    ``gt_mask`` marks the states the positive configuration may take: the appended
    ground-truth candidate and, with ``latent``, every detected candidate within the
    joint's radius of the annotation (those with zero loss), of the joint's type when known;
    an unannotated joint may take any detected candidate. ``aug_mask`` marks the states the
    loss-augmented decode may use (not another person's joint), ``delta`` the Hamming loss
    of a candidate farther than the joint's radius from the annotation. ``rooted_mask``
    marks those of the rooted decode: the root at its zero-loss candidates (any type), every
    other joint at any candidate, another person's included. With ``occluded_latent`` an
    occluded joint (visibility 1) is treated as unannotated.
    """
    n = len(kps)
    gt_mask = np.zeros((n, NUM_JOINTS, k + 1, m), bool)
    aug_mask = np.zeros((n, NUM_JOINTS, k + 1, m), bool)
    rooted_mask = np.zeros((n, NUM_JOINTS, k + 1, m), bool)
    delta = np.zeros((n, NUM_JOINTS, k + 1, m), np.float32)
    for i in range(n):
        kp = kps[i]
        others = views[pv[i]].keypoints
        r = _radius(kp, radius_frac, min_radius_px)
        valid = full.valid[i]  # (J, K+1)
        uv = full.uv[i]
        for j in range(NUM_JOINTS):
            allowed = valid[j].copy()
            anchored = kp[j, 2] > (1 if occluded_latent else 0)
            rooted = valid[j].copy()
            if anchored:
                t = types[i, j]
                tsel = slice(t, t + 1) if t >= 0 else slice(None)
                dist = np.linalg.norm(uv[j] - kp[j, :2], axis=-1)
                gt_mask[i, j, k, tsel] = True
                if latent:
                    near = valid[j, :k] & (dist[:k] <= r)
                    gt_mask[i, j, :k, tsel] |= near[:, None]
                delta[i, j] = (dist > r)[:, None] / NUM_JOINTS
                if j == ROOT:
                    rooted &= dist <= r
                for o in others:
                    if o[j, 2] <= 0 or np.allclose(o, kp):
                        continue
                    near_other = np.linalg.norm(uv[j] - o[j, :2], axis=-1) < r
                    allowed &= ~(near_other & (dist >= r))
            else:
                gt_mask[i, j, :k, :] = valid[j, :k, None]
                allowed[k] = False
                rooted[k] = False
            aug_mask[i, j] = allowed[:, None]
            rooted_mask[i, j] = rooted[:, None]
    return gt_mask, aug_mask, rooted_mask, delta


def _positives(views, params, config, scores, depth, cams, cand, **kw) -> Examples | None:
    """One positive example per annotated person with the root and ``min_joints`` joints."""
    m = config.num_types
    k = cand.score.shape[-1]
    pos_view, pos_kp = [], []
    for vi, v in enumerate(views):
        for kp in v.keypoints:
            if np.sum(kp[:, 2] > 0) >= kw["min_joints"] and kp[ROOT, 2] > 0:
                pos_view.append(vi)
                pos_kp.append(kp)
    if not pos_kp:
        return None
    types = assign_types(np.stack(pos_kp), params.anchors, params.root_centres)
    pv = np.asarray(pos_view)
    kps = np.stack(pos_kp)
    gt = jax.device_get(
        _points(
            scores[pv],
            depth[pv],
            jax.tree.map(lambda x: x[pv], cams),
            jnp.asarray(kps[..., :2], jnp.float32),
            jnp.asarray(kps[..., 2] > 0),
            config,
        )
    )
    base = jax.tree.map(lambda x: x[pv], cand)
    full = jax.device_get(jax.vmap(concat_candidates)(base, gt))
    n = len(pos_kp)
    s = (k + 1) * m
    gt_mask, aug_mask, rooted_mask, delta = _positive_masks(
        kps,
        types,
        full,
        views,
        pv,
        k,
        m,
        kw["radius_frac"],
        kw["min_radius_px"],
        kw["positives"] == "latent",
        kw["occluded"] == "latent",
    )
    limb = None
    if kw["fields"] is not None:
        limb = _limbs(kw["fields"][pv], jax.tree.map(jnp.asarray, full), config)
    rooted = None
    if kw["neighbours"] == "rooted":
        rooted = jnp.asarray(rooted_mask.reshape(n, NUM_JOINTS, s))
    return Examples(
        full,
        jnp.asarray(gt_mask.reshape(n, NUM_JOINTS, s)),
        jnp.asarray(aug_mask.reshape(n, NUM_JOINTS, s)),
        jnp.asarray(delta.reshape(n, NUM_JOINTS, s)),
        jnp.ones((n,), jnp.float32),
        limb,
        rooted,
    )


def _negatives(views, config, cand, box_pad_px: float, fields=None) -> Examples:
    """One negative example per view: the candidates outside all annotated boxes."""
    m = config.num_types
    k = cand.score.shape[-1]
    nv = len(views)
    neg_mask = np.zeros((nv, NUM_JOINTS, k, m), bool)
    weight = np.zeros((nv,), np.float32)
    for vi, v in enumerate(views):
        free = cand.valid[vi].copy()
        for kp in v.keypoints:
            vis = kp[:, 2] > 0
            if not vis.any():
                continue
            lo = kp[vis, :2].min(0)
            hi = kp[vis, :2].max(0)
            pad = 0.2 * (hi - lo) + box_pad_px
            inside = np.all((cand.uv[vi] >= lo - pad) & (cand.uv[vi] <= hi + pad), axis=-1)
            free &= ~inside
        neg_mask[vi] = free[..., None]
        weight[vi] = float(np.all(free.any(axis=1)))
    return Examples(
        cand,
        jnp.zeros((nv, NUM_JOINTS, k * m), bool),
        jnp.asarray(neg_mask.reshape(nv, NUM_JOINTS, k * m)),
        jnp.zeros((nv, NUM_JOINTS, k * m), jnp.float32),
        jnp.asarray(weight),
        None if fields is None else _limbs(fields, jax.tree.map(jnp.asarray, cand), config),
    )


def build_examples(
    views: list[TrainView],
    params: PSParams,
    config: PSConfig,
    *,
    radius_frac: float = 0.5,
    min_radius_px: float = 6.0,
    box_pad_px: float = 16.0,
    min_joints: int = 4,
    positives: str = "latent",
    occluded: str = "annotated",
    neighbours: str = "excluded",
):
    """Positive (per annotated person) and negative (per view) examples.

    Args:
      positives: "latent" (the positive configuration is the best one whose annotated
        joints lie at candidates within their radius of the annotation or at the annotation
        itself) or "annotated" (only the annotation, its detector score read bilinearly).
        A detected candidate near a joint carries its cell's peak score, more than the
        bilinear score at the annotation, and the same zero loss; with "annotated" the
        structured hinge is then violated whenever the appearance weight is positive, which
        drives it to zero. "latent" makes the positive what inference would decode there.
      occluded: "annotated" (an occluded joint anchors the positive like a visible one) or
        "latent" (it is free, like an unannotated joint, and carries no loss): the detector
        cannot see an occluded joint, and asking its weak score to win pushes the
        appearance weights down (docs/pictorial.md measures both).
      neighbours: "excluded" (the loss-augmented decode never takes a candidate on another
        annotated person's same joint, so that other people are not hard negatives of this
        one) or "rooted" (also a second decode whose root is the person's own and whose
        other joints may take anyone's candidates, so that a skeleton built from this
        person's neck and a neighbour's limbs is a violation; the structured hinge takes the
        larger of the two).

    Returns:
      (positives, negatives) :class:`Examples`; negatives use only ``aug_mask`` (the
      person-free region) and ``weight``. With limb fields on every view, both carry the
      limb-field line integrals of their candidates (``limb``).

    Raises:
      ValueError: no views, bad options, views of different sizes, limb fields on some
        views only.
    """
    if not views:
        raise ValueError("build_examples: no training views")
    if positives not in ("latent", "annotated"):
        raise ValueError(
            f"build_examples: positives must be 'latent' or 'annotated', got {positives!r}"
        )
    if occluded not in ("latent", "annotated"):
        raise ValueError(
            f"build_examples: occluded must be 'latent' or 'annotated', got {occluded!r}"
        )
    if neighbours not in NEIGHBOURS:
        raise ValueError(
            f"build_examples: neighbours must be one of {NEIGHBOURS}, got {neighbours!r}"
        )
    shapes = {(v.scores.shape, np.asarray(v.depth).shape) for v in views}
    if len(shapes) != 1:
        raise ValueError(
            f"build_examples: views must share score/depth shapes, got {sorted(shapes)}"
        )
    scores = jnp.asarray(np.stack([v.scores for v in views]))
    depth = jnp.asarray(np.stack([np.asarray(v.depth, np.float32) for v in views]))
    cams = stack_cameras([v.camera for v in views])
    cand = jax.device_get(_virtual(_extract(scores, depth, cams, config), params.anchors, config))
    fields = _view_fields(views)
    pos = _positives(
        views,
        params,
        config,
        scores,
        depth,
        cams,
        cand,
        radius_frac=radius_frac,
        min_radius_px=min_radius_px,
        min_joints=min_joints,
        positives=positives,
        occluded=occluded,
        neighbours=neighbours,
        fields=fields,
    )
    neg = _negatives(views, config, cand, box_pad_px, fields)
    as_jnp = lambda t: None if t is None else jax.tree.map(jnp.asarray, t)
    return as_jnp(pos), as_jnp(neg)


def _view_fields(views) -> jax.Array | None:
    """(V, E, 2, h, w) limb fields of the views, or None when no view has them."""
    if not views_have_limb_fields(views):
        return None
    return jnp.asarray(np.stack([v.limb_fields for v in views]))


# ----------------------------------------------------------------------------- losses


def _best(unaries, pairwise, mask):
    res = tree_max_product(unaries, pairwise, _PARENTS, state_mask=mask)
    return res.root_scores


def positive_terms(params: PSParams, ex: Examples, config: PSConfig):
    """(S(y_gt), max_y S(y) + Delta) of one positive example."""
    un, pw, mask = potentials(params, ex.cand, config, ex.limb)
    s_gt = jnp.max(_best(un, pw, ex.gt_mask & mask))
    s_aug = jnp.max(_best(un + ex.delta, pw, ex.aug_mask & mask))
    if ex.rooted_mask is not None:  # the person's own root with anyone's limbs
        s_aug = jnp.maximum(s_aug, jnp.max(_best(un + ex.delta, pw, ex.rooted_mask & mask)))
    return s_gt, s_aug


def negative_roots(params: PSParams, ex: Examples, config: PSConfig, num_roots: int):
    """The ``num_roots`` best root max-marginals of one negative region."""
    un, pw, mask = potentials(params, ex.cand, config, ex.limb)
    roots = _best(un, pw, ex.aug_mask & mask)
    return jax.lax.top_k(roots, min(num_roots, roots.shape[0]))[0]


def _finite(x):
    return jnp.where(jnp.isfinite(x), x, 0.0)


def loss_terms(
    params: PSParams, pos: Examples, neg: Examples, config: PSConfig, num_neg_roots: int
):
    """Mean positive hinge, mean structured hinge and mean negative hinge."""
    s_gt, s_aug = jax.vmap(positive_terms, (None, 0, None))(params, pos, config)
    wp = pos.weight
    npos = jnp.maximum(jnp.sum(wp), 1.0)
    ok = jnp.isfinite(s_gt)
    hinge_det = jnp.sum(wp * jnp.where(ok, jax.nn.relu(1.0 - _finite(s_gt)), 0.0)) / npos
    hinge_str = (
        jnp.sum(
            wp
            * jnp.where(ok & jnp.isfinite(s_aug), jax.nn.relu(_finite(s_aug) - _finite(s_gt)), 0.0)
        )
        / npos
    )
    roots = jax.vmap(negative_roots, (None, 0, None, None))(params, neg, config, num_neg_roots)
    wn = neg.weight[:, None] * jnp.isfinite(roots)
    hinge_neg = jnp.sum(wn * jax.nn.relu(1.0 + _finite(roots))) / jnp.maximum(
        jnp.sum(neg.weight), 1.0
    )
    return hinge_det, hinge_str, hinge_neg


def margins(params: PSParams, pos: Examples, neg: Examples, config: PSConfig | None = None):
    """Host-side diagnostics: per positive S(y_gt) - max_y[S + Delta] and S(y_gt), per
    negative view -(best root score)."""
    config = config or params.config
    s_gt, s_aug = jax.vmap(positive_terms, (None, 0, None))(params, pos, config)
    roots = jax.vmap(negative_roots, (None, 0, None, None))(params, neg, config, 1)[:, 0]
    keep = np.asarray(neg.weight) > 0
    return {
        "structured": np.asarray(s_gt - s_aug),
        "positive": np.asarray(s_gt),
        "negative": -np.asarray(roots)[keep],
    }


def positive_coverage(pos: Examples, config: PSConfig) -> dict:
    """Host-side diagnostic of what the positives offer the appearance term, per joint.

    Returns a dict of (J,) lists over the positives' annotated joints: ``detected``, the
    share with a detected candidate (not only the annotation's own slot) among their
    zero-loss states; ``outscored``, the share where a candidate with loss scores higher
    than every zero-loss one (where a positive appearance weight favours a wrong state).
    """
    m = config.num_types
    n, nj, _ = pos.gt_mask.shape
    phi = np.asarray(appearance(pos.cand.score, config))  # (N, J, K + 1)
    k1 = phi.shape[-1]
    valid = np.asarray(pos.cand.valid)
    gt = np.asarray(pos.gt_mask).reshape(n, nj, k1, m).any(-1) & valid
    wrong = (np.asarray(pos.delta).reshape(n, nj, k1, m).max(-1) > 0) & valid
    wrong &= np.asarray(pos.aug_mask).reshape(n, nj, k1, m).any(-1)
    anchored = wrong.any(-1) & gt.any(-1) & (np.asarray(pos.weight)[:, None] > 0)
    best_gt = np.where(gt, phi, -np.inf).max(-1)
    best_wrong = np.where(wrong, phi, -np.inf).max(-1)
    share = lambda x: [
        float(np.mean(x[anchored[:, j], j])) if anchored[:, j].any() else 0.0 for j in range(nj)
    ]
    return {
        "detected": share(gt[..., : k1 - 1].any(-1)),
        "outscored": share(best_wrong > best_gt),
        "joints": [int(a) for a in anchored.sum(0)],
    }


def _reg(weights, ref):
    return sum(
        jnp.sum((a - b) ** 2) for a, b in zip(jax.tree.leaves(weights), jax.tree.leaves(ref))
    )


def _ssvm_step(
    init: PSParams,
    pos,
    neg,
    config,
    tx,
    *,
    l2,
    neg_weight,
    num_neg_roots,
    batch_size,
    min_alpha=None,
    min_limb=None,
):
    """The jitted SSVM step ``(weights, optimiser state, key) -> (weights, state, loss,
    (hinge_det, hinge_struct, hinge_neg, reg))`` on batches drawn with ``key``; the weights
    are the entries of the dict it is given (``init.weights()``, plus ``limb`` when the
    limb term is learned)."""
    ref = init.weights()
    if pos.limb is not None:
        ref["limb"] = init.limb
    npos = pos.weight.shape[0]
    nneg = neg.weight.shape[0]

    def loss_fn(w, pos_b, neg_b):
        p = init.with_weights(w)
        hd, hs, hn = loss_terms(p, pos_b, neg_b, config, num_neg_roots)
        reg = 0.5 * l2 * _reg(w, ref)
        return hd + hs + neg_weight * hn + reg, (hd, hs, hn, reg)

    @jax.jit
    def step(w, state, key):
        kp, kn = jax.random.split(key)
        ip = jax.random.randint(kp, (min(batch_size, npos),), 0, npos)
        inn = jax.random.randint(kn, (min(batch_size, nneg),), 0, nneg)
        pos_b = jax.tree.map(lambda x: x[ip], pos)
        neg_b = jax.tree.map(lambda x: x[inn], neg)
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(w, pos_b, neg_b)
        updates, state = tx.update(g, state, w)
        w = optax.apply_updates(w, updates)
        if min_alpha is not None:  # projected step: the evidence never counts against a part
            w = dict(w, alpha=jnp.maximum(w["alpha"], min_alpha))
        if min_limb is not None and "limb" in w:  # nor a limb's evidence against its edge
            w = dict(w, limb=jnp.maximum(w["limb"], min_limb))
        return w, state, loss, aux

    return step


def _run_steps(step, weights, opt_state, key, steps: int, verbose: bool):
    """(final weights, per-step loss terms) of ``steps`` SSVM steps."""
    hist = {"loss": [], "hinge_det": [], "hinge_struct": [], "hinge_neg": [], "reg": []}
    t0 = time.time()
    for it in range(steps):
        weights, opt_state, loss, aux = step(weights, opt_state, jax.random.fold_in(key, it))
        hist["loss"].append(float(loss))
        for name, val in zip(("hinge_det", "hinge_struct", "hinge_neg", "reg"), aux):
            hist[name].append(float(val))
        if verbose and (it % 50 == 0 or it == steps - 1):
            print(
                f"ssvm step {it:4d} loss {float(loss):.4f} det {float(aux[0]):.3f} "
                f"struct {float(aux[1]):.3f} neg {float(aux[2]):.3f} ({time.time() - t0:.1f}s)"
            )
    return weights, hist


def fit(
    views: list[TrainView],
    config: PSConfig,
    *,
    steps: int = 300,
    learning_rate: float = 0.02,
    l2: float = 1e-3,
    neg_weight: float = 1.0,
    num_neg_roots: int = 8,
    batch_size: int = 64,
    seed: int = 0,
    init: PSParams | None = None,
    train_candidates: int | None = None,
    positives: str = "latent",
    occluded: str = "annotated",
    neighbours: str = "excluded",
    min_alpha: float | None = None,
    min_limb: float | None = None,
    verbose: bool = False,
):
    """Fits the weights on annotated views by the structured SVM above.

    Args:
      views: training views (score maps from the detector to be used at test time).
      config: model structure and state space ("3dps" or "2dps"; "argmax" has nothing to fit).
      steps: optimiser steps; each uses ``batch_size`` positives and negatives sampled
        with ``jax.random`` from ``seed``.
      learning_rate: Adam step size.
      l2: weight of 1/2 |theta - theta_0|^2 (theta_0 = :func:`init_params` start).
      neg_weight: weight of the negative hinge.
      init: starting parameters (default: neutral start with fitted mixtures and lengths).
      train_candidates: candidates per part during training (default: config's K). The
        weights do not depend on K; fewer candidates make steps cheaper (the S x S tables
        shrink quadratically) at the price of fewer hard negatives per view. The
        virtual candidates are capped at that count too (``PSConfig`` requires V <= K).
      positives, occluded, neighbours: see :func:`build_examples`.
      min_alpha, min_limb: lower bounds on the appearance and the limb weights (each step
        projected onto alpha >= min_alpha, limb >= min_limb); None leaves them free.

    With limb fields on the views (:class:`TrainView` ``limb_fields``) the per-edge limb
    weights (``PSParams.limb``, from ``init``: 0 at the neutral start) are learned with
    the others; without, they keep their initial values (0: the term off).

    Returns:
      (params with ``trained=True``, history dict of per-step loss terms).
    """
    if config.mode == "argmax":
        raise ValueError("fit: the argmax baseline has no parameters to learn")
    if init is None:
        init = initial_params(views, config, seed=seed)
    train_config = config
    if train_candidates is not None:
        train_config = dataclasses.replace(
            config,
            num_candidates=int(train_candidates),
            virtual_candidates=min(config.virtual_candidates, int(train_candidates)),
        )
    pos, neg = build_examples(
        views, init, train_config, positives=positives, occluded=occluded, neighbours=neighbours
    )
    if pos is None:
        raise ValueError("fit: no annotated person with enough joints in the training views")
    weights = init.weights()
    if pos.limb is not None:
        weights["limb"] = init.limb
    tx = optax.adam(learning_rate)
    opt_state = tx.init(weights)
    npos = pos.weight.shape[0]
    step = _ssvm_step(
        init,
        pos,
        neg,
        train_config,
        tx,
        l2=l2,
        neg_weight=neg_weight,
        num_neg_roots=num_neg_roots,
        batch_size=batch_size,
        min_alpha=None if min_alpha is None else float(min_alpha),
        min_limb=None if min_limb is None else float(min_limb),
    )
    t0 = time.time()
    weights, hist = _run_steps(step, weights, opt_state, jax.random.key(seed), steps, verbose)
    hist["num_positives"] = int(npos)
    hist["num_negative_views"] = int(np.sum(np.asarray(neg.weight) > 0))
    hist["positive_coverage"] = positive_coverage(pos, train_config)
    hist["seconds"] = time.time() - t0
    return init.with_weights(weights, trained=True), hist
