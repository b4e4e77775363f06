"""Exact multi-person inference of the single-view model, jitted and vmapped over views."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.ops._tracing import count_trace
from mvpose_jax.ops.nms import greedy_suppression
from mvpose_jax.ops.tree import tree_backtrack, tree_max_product
from mvpose_jax.pictorial.candidates import Candidates, extract_candidates, with_virtual
from mvpose_jax.pictorial.config import PSConfig
from mvpose_jax.pictorial.limbs import NUM_LIMBS, limb_scores
from mvpose_jax.pictorial.model import PSParams, appearance
from mvpose_jax.skeleton import NUM_JOINTS, PARENTS

_PARENTS = tuple(int(p) for p in PARENTS)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Skeletons2D:
    """Skeletons detected in one view (P = max_people; leading V axis from detect_views).

    Attributes:
      uv: (P, J, 2) joint pixels of the original image.
      xyz_cam: (P, J, 3) joints in the camera frame, mm (zeros where joint_valid is False).
      joint_valid: (P, J) bool, the joint has depth, hence a 3D position.
      types: (P, J) int32 mixture types.
      part_scores: (P, J) detector score in [0, 1] at each joint's candidate.
      score: (P,) total model score S of Eq. (1) (the root max-marginal).
      valid: (P,) bool, the slot holds a skeleton (slots are sorted by score).
    """

    uv: jax.Array
    xyz_cam: jax.Array
    joint_valid: jax.Array
    types: jax.Array
    part_scores: jax.Array
    score: jax.Array
    valid: jax.Array

    @property
    def num_valid(self) -> int:
        return int(np.sum(np.asarray(self.valid)))


def part_box_overlap(uv_a: jax.Array, uv_b: jax.Array, box: float) -> jax.Array:
    """Mean over joints of the IoU of equal squares (side ``box``) centred at the joints.

    Args:
      uv_a: (..., J, 2); uv_b: (..., J, 2), broadcastable.

    Returns:
      (...) mean IoU in [0, 1].
    """
    d = jnp.abs(uv_a - uv_b)
    side = jnp.maximum(box - d, 0.0)
    inter = side[..., 0] * side[..., 1]
    iou = inter / (2.0 * box * box - inter)
    # The mean over the (few) joints written out: one elementwise fusion on CPU, where a
    # reduction over a short minor axis becomes a separate library call.
    total = iou[..., 0]
    for i in range(1, iou.shape[-1]):
        total = total + iou[..., i]
    return total / iou.shape[-1]


def greedy_nms(scores: jax.Array, ok: jax.Array, overlap: jax.Array, thresh: float) -> jax.Array:
    """Greedy suppression of items given in decreasing score order: item i is kept when it
    is ``ok`` and no kept item before it overlaps it by more than ``thresh``
    (:func:`mvpose_jax.ops.greedy_suppression`).

    Args:
      scores: (R,) unused for ordering (items must already be sorted); kept for clarity.
      ok: (R,) bool candidates.
      overlap: (R, R) pairwise overlap.

    Returns:
      (R,) bool kept.
    """
    del scores
    return greedy_suppression(ok, overlap > thresh)


_CHILDREN = tuple(c for c in range(NUM_JOINTS) if _PARENTS[c] >= 0)
_EDGE_PARENTS = tuple(_PARENTS[c] for c in _CHILDREN)


def edge_tables(params: PSParams, cand: Candidates, config: PSConfig, limb=None) -> tuple:
    """Pairwise tables of Eq. (1), one (S, S) array per edge, for the tree kernel.

    Entry ``[kp * m + tp, kc * m + tc]`` of child c's table is
    ``w_c^{tp,tc} . psi(l_p[kp], l_c[kc], tc) + b_c^{tp,tc}``, the same scores as
    :func:`~mvpose_jax.pictorial.model.potentials`. All E edges are built together as one
    elementwise expression over (E, Kp, mp, S_child), with the 5-feature dot product and the
    3D norm written out term by term: on CPU one vectorised fusion, where the einsum and the
    norm reduction of the model's formulation become several small library calls. Inputs
    must be finite (the one-hot expansion below multiplies them by zeros).

    Args:
      params: model parameters (m types).
      cand: candidates with K per part.
      config: the model's config.
      limb: optional (J, K, K) limb-field line integrals
        (:func:`mvpose_jax.pictorial.limbs.limb_scores`); child c's table then adds
        ``params.limb[c] * limb[c, kp, kc]`` to every type pair. None: the term is off (the
        tables are exactly those without it).

    Returns:
      tuple of J entries: None at the root, else (K * m, K * m) float32.
    """
    k = cand.score.shape[1]
    m = params.num_types
    if config.mode == "argmax":
        zero = jnp.zeros((k * m, k * m), jnp.float32)
        return tuple(None if p < 0 else zero for p in _PARENTS)
    ch, pa = np.asarray(_CHILDREN), np.asarray(_EDGE_PARENTS)
    # Child quantities expanded to the child's S = K * m states (column s = kc * m + tc) by
    # products with constant one-hot matrices: exact (one term of 1 * x, the rest 0 * y),
    # and a dot is never fused into its consumer, so the table expression below indexes
    # every operand by plain loop indices (the long column axis is the minor one) instead
    # of dividing state indices by m per element.
    by_cand = jnp.asarray(np.repeat(np.eye(k, dtype=np.float32), m, axis=0))  # (S, K)
    by_type = jnp.asarray(np.tile(np.eye(m, dtype=np.float32), (k, 1)))  # (S, m)
    hi = jax.lax.Precision.HIGHEST
    col_uv = jnp.einsum("sk,ekd->esd", by_cand, cand.uv[ch], precision=hi)  # (E, S, 2)
    col_anchor = jnp.einsum("st,etd->esd", by_type, params.anchors[ch], precision=hi)
    col_w = jnp.einsum("st,eptf->epsf", by_type, params.w[ch], precision=hi)  # (E, mp, S, 5)
    col_b = jnp.einsum("st,ept->eps", by_type, params.b_edge[ch], precision=hi)  # (E, mp, S)
    up = cand.uv[pa][:, :, None, None, :]  # (E, Kp, 1, 1, 2)
    rel = ((col_uv[:, None, None] - up) - col_anchor[:, None, None]) / config.disp_scale_px
    dc, dr = rel[..., 0], rel[..., 1]  # (E, Kp, 1, S)
    w = col_w[:, None]  # (E, 1, mp, S, 5)
    e = w[..., 1] * dc + w[..., 2] * (dc * dc) + w[..., 3] * dr + w[..., 4] * (dr * dr)
    if config.use_3d:
        col_xyz = jnp.einsum("sk,ekd->esd", by_cand, cand.xyz[ch], precision=hi)  # (E, S, 3)
        col_dv = jnp.einsum(
            "sk,ek->es", by_cand, cand.depth_valid[ch].astype(jnp.float32), precision=hi
        )
        diff = col_xyz[:, None, :, :] - cand.xyz[pa][:, :, None, :] + 1e-9  # (E, Kp, S, 3)
        sq = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
        d = jnp.sqrt(sq) / 1000.0
        length = params.lengths[ch][:, None, None] if config.length_anchor else 0.0
        d3 = jnp.minimum(jnp.abs(d - length), config.max_d3_m)
        both = (col_dv[:, None, :] > 0.5) & cand.depth_valid[pa][:, :, None]
        d3 = jnp.where(both, d3, config.missing_depth_m)
        e = e + w[..., 0] * d3[:, :, None, :]
    e = e + col_b[:, None]
    if limb is not None:
        col_limb = jnp.einsum("sk,epk->eps", by_cand, limb[ch], precision=hi)  # (E, Kp, S)
        e = e + params.limb[ch][:, None, None, None] * col_limb[:, :, None, :]
    stacked = e.reshape(len(_CHILDREN), k * m, k * m)
    tables = [None] * NUM_JOINTS
    for i, c in enumerate(_CHILDREN):
        tables[c] = stacked[i]
    return tuple(tables)


def _unaries(params: PSParams, cand: Candidates, config: PSConfig):
    """(J, S) unary scores and (J, S) state mask, as in :func:`.model.potentials`."""
    nj, k = cand.score.shape
    m = params.num_types
    phi = appearance(cand.score, config)
    mask = jnp.repeat(cand.valid, m, axis=1)
    if config.mode == "argmax":
        return jnp.repeat(phi, m, axis=1), mask
    unaries = params.alpha[:, None, None] * phi[:, :, None] + params.b_node[:, None, :]
    return unaries.reshape(nj, k * m), mask


def _slots(cand: Candidates, uv, k_idx, types, scores, keep, p: int) -> Skeletons2D:
    """The first ``p`` kept items (given in decreasing score order) as P skeleton slots.

    Args:
      uv: (R, J, 2) joint pixels of R decoded items; k_idx, types: (R, J) their candidate
        index and type per joint.
      scores: (R,) their scores; keep: (R,) bool.
    """
    r = keep.shape[0]
    # The first P kept items (already in score order): one top_k of their negated positions.
    order = jnp.where(keep, -jnp.arange(r), -(r + jnp.arange(r)))
    if r >= p:
        _, pick = jax.lax.top_k(order, p)
    else:
        pick = jnp.concatenate([jax.lax.top_k(order, r)[1], jnp.zeros((p - r,), jnp.int32)])
    slot_ok = keep[pick] & (jnp.arange(p) < r)
    sel_k = k_idx[pick]  # (P, J)
    jj = jnp.arange(NUM_JOINTS)[None, :]
    dvalid = cand.depth_valid[jj, sel_k] & slot_ok[:, None]

    def put(x, fill):
        shape = (p,) + (1,) * (x.ndim - 1)
        return jnp.where(slot_ok.reshape(shape), x, jnp.asarray(fill, x.dtype))

    return Skeletons2D(
        uv=put(uv[pick], 0.0),
        xyz_cam=jnp.where(dvalid[..., None], cand.xyz[jj, sel_k], 0.0),
        joint_valid=dvalid,
        types=put(types[pick].astype(jnp.int32), 0),
        part_scores=put(cand.score[jj, sel_k], 0.0),
        score=put(scores[pick], -jnp.inf),
        valid=slot_ok,
    )


def _decode_nms(unaries, mask, tables, cand: Candidates, config: PSConfig, m: int):
    """``decoding="nms"``: the top root states, backtracked together, then box NMS."""
    # The tables feed both the upward pass and the argmax table below. Without the barrier
    # XLA:CPU fuses the whole table expression into each of their reductions and computes
    # it once per consumer.
    kept = iter(jax.lax.optimization_barrier([t for t in tables if t is not None]))
    tables = tuple(None if t is None else next(kept) for t in tables)
    result = tree_max_product(unaries, tables, _PARENTS, state_mask=mask)
    # The best child state for every parent state (the full argmax table, built with the
    # states leading) costs less here than gathering the 32 decodes' rows level by level.
    result = dataclasses.replace(result, best_child=result.argmax)
    num_states = unaries.shape[1]
    r = min(config.num_roots, num_states)
    top_vals, top_idx = jax.lax.top_k(result.root_scores, r)
    ok = jnp.isfinite(top_vals) & (top_vals > config.threshold)
    states = tree_backtrack(result, top_idx)  # (R, J), all roots decoded together
    return states // m, states % m, top_vals, ok


def _decode_exclusive(unaries, mask, tables, cand: Candidates, config: PSConfig, m: int):
    """``decoding="exclusive"``: P max-product passes, each over the candidates that the
    skeletons of the earlier passes left free.

    A pass's best score can only fall as candidates are removed, so the P results come out
    in decreasing score order, and once a pass finds nothing above the threshold neither
    does any later one (it removes nothing).
    """
    k = cand.score.shape[1]

    def one_pass(free, _):
        result = tree_max_product(
            unaries, tables, _PARENTS, state_mask=mask & jnp.repeat(free, m, axis=1)
        )
        best, root = jax.lax.top_k(result.root_scores, 1)
        states = tree_backtrack(result, root)[0]  # (J,)
        ok = jnp.isfinite(best[0]) & (best[0] > config.threshold)
        used = jnp.arange(k)[None, :] == (states // m)[:, None]  # (J, K)
        return free & ~(used & ok), (states, best[0], ok)

    _, (states, scores, ok) = jax.lax.scan(one_pass, cand.valid, None, length=config.max_people)
    return states // m, states % m, scores, ok


def decode(params: PSParams, cand: Candidates, config: PSConfig, limb=None) -> Skeletons2D:
    """Max-product, multi-person decoding (``config.decoding``) and NMS for one view.

    ``limb``: optional (J, K, K) limb-field line integrals (see :func:`edge_tables`).
    """
    m = params.num_types
    unaries, mask = _unaries(params, cand, config)
    tables = edge_tables(params, cand, config, limb)
    if config.decoding == "exclusive":
        k_idx, types, scores, ok = _decode_exclusive(unaries, mask, tables, cand, config, m)
    else:
        k_idx, types, scores, ok = _decode_nms(unaries, mask, tables, cand, config, m)
    uv = cand.uv[jnp.arange(NUM_JOINTS)[None, :], k_idx]
    overlap = part_box_overlap(uv[:, None], uv[None, :], config.part_box_px)
    keep = greedy_nms(scores, ok, overlap, config.nms_overlap)
    return _slots(cand, uv, k_idx, types, scores, keep, config.max_people)


def _detect_impl(
    params: PSParams, scores, depth, camera, config: PSConfig, limb_fields=None
) -> Skeletons2D:
    count_trace("pictorial.detect")
    # depth keeps its dtype (e.g. uint16): only the window readings are converted.
    cand = extract_candidates(scores.astype(jnp.float32), depth, camera, config)
    cand = with_virtual(cand, params.anchors, config)
    limb = None
    if limb_fields is not None and config.mode != "argmax":
        limb = limb_scores(limb_fields, cand, config)
    return decode(params, cand, config, limb)


_detect_jit = jax.jit(_detect_impl, static_argnames=("config",))


def _detect_views_impl(
    params: PSParams, scores, depth, cameras, config: PSConfig, batching: str, limb_fields=None
) -> Skeletons2D:
    one = lambda s, d, c, f: _detect_impl(params, s, d, c, config, f)
    if batching == "vmap":
        return jax.vmap(one)(scores, depth, cameras, limb_fields)
    return jax.lax.map(lambda a: one(*a), (scores, depth, cameras, limb_fields))


_detect_views_jit = jax.jit(_detect_views_impl, static_argnames=("config", "batching"))


def _resolve_config(params: PSParams, config) -> PSConfig:
    """The config to run ``params`` with: theirs, or an override of inference settings."""
    if not isinstance(params, PSParams):
        raise ValueError(f"params must be PSParams, got {type(params).__name__}")
    if config is None:
        return params.config
    config = PSConfig.from_mapping(config)
    if config.structure() != params.config.structure():
        raise ValueError(
            "config does not match the parameters' model structure (mode, num_types, "
            "length_anchor, disp_scale_px, max_d3_m, missing_depth_m): "
            f"{config.structure()} vs {params.config.structure()}"
        )
    return config


def _host(x):
    """Concrete inputs as host NumPy arrays (so that their values can be checked); traced
    inputs (inside a caller's jit / vmap) pass through and get shape checks only."""
    if isinstance(x, jax.core.Tracer):
        return x
    x = np.asarray(x)
    if x.dtype.kind not in "fiu" and x.dtype != np.bool_:
        raise ValueError(f"expected a numeric array, got dtype {x.dtype}")
    if x.dtype == np.float64:
        x = x.astype(np.float32)
    return x


def _read_limb_fields(params: PSParams, limb_fields):
    """The limb fields inference reads: None when the parameters' limb weights are all 0
    (the term would add nothing, so its K x K tables are not computed); traced weights
    (inside a caller's jit) keep the fields."""
    if limb_fields is None or isinstance(params.limb, jax.core.Tracer):
        return limb_fields
    return limb_fields if params.limb_on else None


def _check_limb_fields(limb_fields, scores, *, batched: bool) -> None:
    """Raises ValueError for limb fields that do not fit the score maps."""
    if limb_fields is None:
        return
    lead = scores.shape[:1] if batched else ()
    expected = lead + (NUM_LIMBS, 2) + tuple(scores.shape[-2:])
    if tuple(limb_fields.shape) != expected:
        raise ValueError(
            f"limb_fields must be {expected} ({'V, ' if batched else ''}edges, (x, y), the "
            f"score maps' h, w), got shape {tuple(limb_fields.shape)}"
        )
    if isinstance(limb_fields, np.ndarray) and not np.all(np.isfinite(limb_fields)):
        raise ValueError("limb_fields contain NaN/inf values")


def _check_inputs(
    params: PSParams, scores, depth, camera: geometry.Camera, config: PSConfig, *, batched: bool
) -> None:
    """Raises ValueError for inputs inference cannot interpret (see :func:`detect`)."""
    if not params.trained and config.mode != "argmax":
        raise ValueError(
            "params are untrained: fit them (pictorial.fit) or load shipped ones "
            "(pictorial.load_params); init_params(..., trained=True) to force"
        )
    if params.b_node.shape != (NUM_JOINTS, config.num_types):
        raise ValueError(
            f"params have b_node {params.b_node.shape}, config wants "
            f"{(NUM_JOINTS, config.num_types)}"
        )
    lead = 1 if batched else 0
    if scores.ndim != 3 + lead or scores.shape[lead] != NUM_JOINTS:
        raise ValueError(
            f"scores must be {'(V, ' if batched else '('}{NUM_JOINTS}, h, w), "
            f"got shape {scores.shape}"
        )
    if depth.ndim != 2 + lead:
        raise ValueError(f"depth must be {'(V, H, W)' if batched else '(H, W)'}, got {depth.shape}")
    if batched and scores.shape[0] != depth.shape[0]:
        raise ValueError(f"scores have {scores.shape[0]} views but depth has {depth.shape[0]}")
    hh, ww = depth.shape[-2:]
    if (hh, ww) != (camera.height, camera.width):
        raise ValueError(
            f"depth is {hh}x{ww} (H x W) but the camera is {camera.height}x{camera.width}"
        )
    h, w = scores.shape[-2:]
    exp_h = hh * config.input_scale / config.stride
    exp_w = ww * config.input_scale / config.stride
    if abs(h - exp_h) > 1 or abs(w - exp_w) > 1:
        raise ValueError(
            f"score maps {h}x{w} do not fit a {hh}x{ww} depth image at stride {config.stride} "
            f"and input_scale {config.input_scale} (expected about {exp_h:.1f}x{exp_w:.1f})"
        )
    # One min and one max per array: NaN propagates through both, so any NaN, inf or
    # out-of-range value fails the range test, and only then is it looked at closer.
    if isinstance(scores, np.ndarray) and scores.size:
        s = scores
        lo, hi = s.min(), s.max()
        if not (lo >= 0 and hi <= 1):
            bad = int(np.sum(~np.isfinite(s)))
            if bad:
                raise ValueError(f"scores contain {bad} NaN/inf values")
            raise ValueError(f"scores must lie in [0, 1], got range [{lo:.3g}, {hi:.3g}]")
    if isinstance(depth, np.ndarray) and depth.size and depth.dtype.kind != "u":
        d = depth
        lo, hi = d.min(), d.max()
        if not (lo >= 0 and np.isfinite(hi)):
            raise ValueError("depth must be finite and >= 0 (mm, 0 = no reading)")


def detect(
    params: PSParams,
    scores,
    depth,
    camera: geometry.Camera,
    *,
    config: PSConfig | dict | None = None,
    limb_fields=None,
) -> Skeletons2D:
    """Detects the skeletons of an unknown number of people in one view.

    Args:
      params: trained :class:`PSParams` (or :func:`~.model.argmax_params`).
      scores: (J, h, w) float32 detector scores in [0, 1] (stride-8 maps).
      depth: (H, W) depth, mm, 0 = no reading (uint16 or float).
      camera: the view's :class:`~mvpose_jax.geometry.Camera` (H x W image).
      config: inference settings overriding ``params.config`` (same model structure).
      limb_fields: optional (E, 2, h, w) float32 limb fields of the view on the score maps'
        cells (E = 9 edges of :data:`mvpose_jax.skeleton.TREE_EDGES`; the detector's
        ``predict_outputs(...)["limb_fields"]``): adds the appearance pairwise term with the
        weights ``params.limb``. None (the default): the term is off, as with parameters
        whose limb weights are 0 (whose fields are then not read).

    Returns:
      :class:`Skeletons2D` with P = config.max_people slots.

    Raises:
      ValueError: untrained parameters, a config of another structure, scores/depth of
        incompatible sizes, NaN or out-of-range scores, negative depth, limb fields that do
        not fit the score maps.
    """
    config = _resolve_config(params, config)
    scores, depth = _host(scores), _host(depth)
    _check_inputs(params, scores, depth, camera, config, batched=False)
    if limb_fields is not None:
        limb_fields = _host(limb_fields)
        _check_limb_fields(limb_fields, scores, batched=False)
    limb_fields = _read_limb_fields(params, limb_fields)
    return _detect_jit(params, scores, depth, camera, config=config, limb_fields=limb_fields)


def detect_views(
    params: PSParams,
    scores,
    depth,
    cameras: geometry.Camera | geometry.Rig,
    *,
    config: PSConfig | dict | None = None,
    batching: str = "vmap",
    limb_fields=None,
) -> Skeletons2D:
    """:func:`detect` over the V views of a frame, in one compiled program.

    Args:
      scores: (V, J, h, w); depth: (V, H, W); cameras: a Camera with arrays stacked over V
        or a :class:`~mvpose_jax.geometry.Rig`.
      limb_fields: optional (V, E, 2, h, w) limb fields (see :func:`detect`).
      batching: "vmap" (``jax.vmap`` of :func:`detect`'s kernel, the default: one program
        over all views, the fastest on CPU) or "map" (``lax.map``: the single-view program
        once per view). Both give the same skeletons.

    Returns:
      :class:`Skeletons2D` with a leading V axis (V = 0 gives empty arrays).
    """
    config = _resolve_config(params, config)
    if isinstance(cameras, geometry.Rig):
        cameras = cameras.cameras
    scores, depth = _host(scores), _host(depth)
    _check_inputs(params, scores, depth, cameras, config, batched=True)
    if limb_fields is not None:
        limb_fields = _host(limb_fields)
        _check_limb_fields(limb_fields, scores, batched=True)
    limb_fields = _read_limb_fields(params, limb_fields)
    v = scores.shape[0]
    if cameras.focal.shape[0] != v:
        raise ValueError(f"{v} views of scores but {cameras.focal.shape[0]} cameras")
    if v == 0:
        p = config.max_people
        j = NUM_JOINTS
        return Skeletons2D(
            jnp.zeros((0, p, j, 2)),
            jnp.zeros((0, p, j, 3)),
            jnp.zeros((0, p, j), bool),
            jnp.zeros((0, p, j), jnp.int32),
            jnp.zeros((0, p, j)),
            jnp.zeros((0, p)),
            jnp.zeros((0, p), bool),
        )
    if batching not in ("map", "vmap"):
        raise ValueError(f"batching must be 'map' or 'vmap', got {batching!r}")
    return _detect_views_jit(
        params, scores, depth, cameras, config=config, batching=batching, limb_fields=limb_fields
    )


def to_coco_results(skeletons: Skeletons2D, image_id: int) -> list[dict]:
    """COCO-style results of one view: {"image_id", "score", "keypoints": 10 x (x, y, v)}."""
    s = jax.device_get(skeletons)
    out = []
    for i in np.flatnonzero(np.asarray(s.valid)):
        kp = np.concatenate([np.asarray(s.uv[i]), np.ones((NUM_JOINTS, 1))], axis=1)
        out.append(
            {
                "image_id": int(image_id),
                "category_id": 1,
                "score": float(s.score[i]),
                "keypoints": [float(x) for x in kp.ravel()],
            }
        )
    return out
