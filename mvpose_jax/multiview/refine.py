"""Multi-view RGB-D refinement of 3D skeletons (paper Sec. 3.3.2, Eq. 2), solved exactly.

Energy
------
For joint positions ``X`` (J, 3) in the room frame (mm), views ``v`` of a rig, score maps
``S_v`` (J, h, w) and depth images ``D_v`` (H, W)::

    E(X) = sum_i [ lam1 * Phi_conf_i(X_i) + lam2 * Phi_depth_i(X_i) ]
           + sum_{(i, j) in TREE_EDGES} Psi_ij(X_i, X_j)

* ``Phi_conf_i(P) = sum_v (1 - conf_v,i(P))``, where ``conf_v,i`` is part ``i``'s score map in
  view ``v`` after the generalized distance transform (``ops.distance_transform_2d`` with
  coefficients ``a``, ``b`` in score-cell units; values stay in [0, 1]) sampled bilinearly at
  the projection of ``P``. A score cell (r, c) is centred at pixel
  ``(stride * c + offset, stride * r + offset)`` (defaults 8 and 3.5); pixels between the
  image border and the outermost cell centres take the border cells' value. A view in which
  ``P`` does not project inside the image (or lies less than ``near_mm`` in front of the
  camera) gives ``conf = 0``, i.e. the full cost 1: no evidence is the worst evidence, so a
  joint never gains by leaving the views.
* ``Phi_depth_i(P) = sum_v min(|D_v(proj_v(P)) - Z_v(P)| / 1000, tau)`` in metres, with ``D_v``
  the 7 x 7 masked-median-filtered depth (``ops.masked_median_filter``, zeros ignored),
  sampled bilinearly over the neighbouring pixels that have a reading (weights of missing
  pixels dropped and the rest renormalised). Missing depth (no neighbour with a reading), a
  projection outside the image, or a point behind the camera cost ``tau`` (default 0.3 m),
  the same as a surface farther than ``tau``: occluders and far-off background cannot
  dominate, and a depth image with no reading at all makes the term a constant.
* ``Psi_ij = | ||X_i - X_j|| - mu_ij | / 1000`` in metres, ``mu_ij`` the mean part lengths of
  the training data (:func:`mean_part_lengths`), one per edge of ``skeleton.TREE_EDGES``.

With confidences in [0, 1] and distances in metres, the paper's ``lam1 = 2``, ``lam2 = 0.5``
are meaningful defaults: one view's full confidence is worth 2, a 10 cm depth residual 0.05
per view, a 10 cm part-length error 0.1.

Inference
---------
Head and neck are fixed (the paper does not update them); the 8 other joints each take a
label from a cube of ``k**3`` displacements with spacing ``step`` mm centred on the current
position. The paper's schedule {(3, 50), (5, 10), (7, 2), (7, 1)} (steps in
cm) is :data:`PAPER_SCHEDULE` = ((3, 500), (5, 100), (7, 20), (7, 10)) with steps in mm; it runs
coarse to fine, each stage re-centred on the previous solution.
Every stage is solved exactly: the fixed neck is a single-state root whose edges to the
shoulders fold into the shoulders' unaries, and the remaining forest (two arms with hips) is
solved by min-sum dynamic programming over all ``k**3`` labels of every free joint.

Pair costs depend on the two labels only through their difference, so each edge's cost is a
table over the ``(2k - 1)**3`` label differences (2197 square roots instead of 117,649 for
k = 7), and a message is the min-plus correlation of that table with the child's costs,
computed as a loop over child labels with the skeleton batch as the minor (vectorised) axis:
:func:`mvpose_jax.ops.lattice_tree_min_sum`, checked against the dense tree kernel
:func:`mvpose_jax.ops.tree_min_sum` and brute force in the tests.

Missing joints (``valid`` False, or non-finite coordinates) are initialised before the
first stage: the neck at the mean of the valid shoulders (else the head, else the mean of
all valid joints); every other missing joint at its parent's position, top-down; they are
then optimised like the others and flagged in :attr:`RefineResult.initialized`. A skeleton
none of whose valid joints projects into any view, or with no valid joint at all, is
returned as initialised (valid joints unchanged, missing ones filled as above or 0 when
nothing is valid; ``in_view`` False), never NaN.

Beyond the paper, an optional continuous final stage (``polish_steps > 0``) runs Adam
(optax) on the same energy, differentiable through the bilinear sampling, and keeps the
best iterate only where it lowers the energy of the discrete solution.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mvpose_jax import geometry, ops
from mvpose_jax.skeleton import HEAD, LSHO, NECK, NUM_JOINTS, RSHO, TREE_EDGES

#: the paper's label schedule, (k, step in mm): (3, 50 cm), (5, 10 cm), (7, 2 cm), (7, 1 cm).
PAPER_SCHEDULE: tuple[tuple[int, float], ...] = ((3, 500.0), (5, 100.0), (7, 20.0), (7, 10.0))
#: joints the refinement does not move (the paper keeps head and neck).
FIXED_JOINTS: tuple[int, ...] = (HEAD, NECK)
NUM_EDGES = len(TREE_EDGES)


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """Static (hashable) settings of the energy; see the module docstring.

    Attributes:
      stride: score-map stride in pixels.
      offset: pixel coordinate of the centre of score cell 0.
      dt_a: (ay, ax) quadratic coefficients of the distance transform, per cell**2.
      dt_b: (by, bx) linear coefficients of the distance transform, per cell.
      tau_m: truncation of the depth residual, metres; also the cost of missing depth.
      near_mm: points closer than this in front of a camera count as outside that view.
      median_size: side of the masked median filter applied to depth, pixels.
    """

    stride: float = 8.0
    offset: float = 3.5
    dt_a: tuple[float, float] = (0.01, 0.01)
    dt_b: tuple[float, float] = (0.0, 0.0)
    tau_m: float = 0.3
    near_mm: float = 100.0
    median_size: int = 7


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PreparedMaps:
    """Per-frame inputs of the energy, computed once by :func:`prepare_maps`.

    Attributes:
      conf: (V, J, h, w) float32 in [0, 1], distance-transformed score maps.
      depth: (V, H, W) float32 mm, median-filtered depth, 0 where there is no reading.
    """

    conf: jax.Array
    depth: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Output of the refinement (leading batch axes where batched).

    Attributes:
      joints: (..., J, 3) refined joints, room frame, mm.
      energy: (...) final energy E of ``joints``.
      initial_energy: (...) energy of the initial (missing-joint-initialised) skeleton.
      stage_energies: (..., S) energy after each discrete stage.
      discrete_energy: (...) energy after the last discrete stage (before polishing).
      polished: (...) bool, True where the continuous stage lowered the energy and was kept.
      initialized: (..., J) bool, joints that were missing and initialised.
      in_view: (...) bool, False where the skeleton was returned unchanged (no valid joint,
        or no valid joint projecting into any view).
    """

    joints: jax.Array
    energy: jax.Array
    initial_energy: jax.Array
    stage_energies: jax.Array
    discrete_energy: jax.Array
    polished: jax.Array
    initialized: jax.Array
    in_view: jax.Array


# --------------------------------------------------------------------------- validation


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_schedule(schedule) -> tuple[tuple[int, float], ...]:
    try:
        sched = tuple((int(k), float(s)) for k, s in schedule)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"refine: schedule must be a sequence of (k, step_mm), got {schedule!r}"
        ) from e
    if not sched:
        raise ValueError("refine: schedule is empty")
    for k, s in sched:
        if k < 1 or not np.isfinite(s) or s <= 0:
            raise ValueError(f"refine: bad schedule stage (k={k}, step={s}); need k >= 1, step > 0")
    return sched


def _check_lambdas(lambdas, batch_shape: tuple[int, ...] | None = None) -> jax.Array:
    lam = jnp.asarray(lambdas, jnp.float32)
    if lam.ndim == 0 or lam.shape[-1] != 2:
        raise ValueError(
            f"refine: lambdas must have a trailing axis of 2 (lambda1, lambda2), "
            f"got shape {lam.shape}"
        )
    if _is_concrete(lambdas) and _is_concrete(lam):
        arr = np.asarray(lam)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"refine: lambdas must be finite and >= 0, got {arr.tolist()}")
    return lam


def _check_part_lengths(part_lengths) -> jax.Array:
    if part_lengths is None:
        part_lengths = DEFAULT_PART_LENGTHS_MM
    mu = jnp.asarray(part_lengths, jnp.float32)
    if mu.shape != (NUM_EDGES,):
        raise ValueError(
            f"refine: part_lengths must have shape ({NUM_EDGES},) (one per "
            f"skeleton.TREE_EDGES edge), got {mu.shape}"
        )
    if _is_concrete(part_lengths) and _is_concrete(mu):
        arr = np.asarray(mu)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"refine: part_lengths must be finite and >= 0 mm, got {arr.tolist()}")
    return mu


def _check_maps(maps: PreparedMaps, rig: geometry.Rig) -> None:
    V = rig.num_views
    H, W = rig.image_size
    if maps.conf.ndim != 4 or maps.conf.shape[:2] != (V, NUM_JOINTS):
        raise ValueError(
            f"refine: score maps must have shape (V={V}, J={NUM_JOINTS}, h, w), "
            f"got {maps.conf.shape}"
        )
    if maps.conf.shape[2] < 2 or maps.conf.shape[3] < 2:
        raise ValueError(f"refine: score maps must be at least 2x2 cells, got {maps.conf.shape}")
    if maps.depth.shape != (V, H, W):
        raise ValueError(
            f"refine: depth must have shape (V, H, W) = {(V, H, W)} to match the "
            f"rig, got {maps.depth.shape}"
        )


# --------------------------------------------------------------------------- part lengths

#: fallback part lengths (mm) per TREE_EDGES edge when none are given: typical adult
#: proportions (head-neck, neck-shoulder x2, shoulder-hip x2, upper arm x2, forearm x2).
DEFAULT_PART_LENGTHS_MM: np.ndarray = np.array(
    [250.0, 190.0, 190.0, 500.0, 500.0, 290.0, 290.0, 260.0, 260.0], np.float32
)


def mean_part_lengths(data, valid=None) -> np.ndarray:
    """Mean length of every inference-tree part over a training set.

    Args:
      data: a (N, J, 3) array of skeletons (mm, any common frame), or an iterable of
        frames with ``persons3d`` (e.g. an ``MVORDataset``), or of ``Person3D``.
      valid: (N, J) bool for an array input (default: all finite joints).

    Returns:
      (9,) float32 mm, one mean per edge of ``skeleton.TREE_EDGES``; an edge never observed
      with both ends valid raises ValueError.
    """
    if isinstance(data, np.ndarray | jax.Array):
        joints = np.asarray(data, np.float64)
        if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
            raise ValueError(
                f"mean_part_lengths: expected (N, {NUM_JOINTS}, 3), got {joints.shape}"
            )
        ok = np.all(np.isfinite(joints), -1)
        if valid is not None:
            valid = np.asarray(valid, bool)
            if valid.shape != joints.shape[:2]:
                raise ValueError(
                    f"mean_part_lengths: valid shape {valid.shape} does not match "
                    f"joints {joints.shape[:2]}"
                )
            ok &= valid
    else:
        people = []
        for item in data:
            people.extend(getattr(item, "persons3d", [item]))
        if not people:
            raise ValueError("mean_part_lengths: no skeletons in the data")
        joints = np.stack([np.asarray(p.keypoints, np.float64) for p in people])
        ok = np.stack([np.asarray(p.visibility) > 0 for p in people])
        ok &= np.all(np.isfinite(joints), -1)
    out = np.zeros(NUM_EDGES, np.float32)
    for e, (i, j) in enumerate(TREE_EDGES):
        both = ok[:, i] & ok[:, j]
        if not np.any(both):
            raise ValueError(f"mean_part_lengths: edge {e} ({i}, {j}) never has both joints valid")
        out[e] = np.linalg.norm(joints[both, i] - joints[both, j], axis=-1).mean()
    return out


# --------------------------------------------------------------------------- maps


def prepare_maps(score_maps, depth, config: EnergyConfig = EnergyConfig()) -> PreparedMaps:
    """Distance-transforms score maps and median-filters depth (once per frame; jittable).

    Args:
      score_maps: (V, J, h, w) part scores in [0, 1] (values are clipped to [0, 1]).
      depth: (V, H, W) depth, mm (uint16 or float), 0 where there is no reading.
      config: energy settings (distance-transform coefficients, median size).

    Returns:
      :class:`PreparedMaps`.
    """
    from mvpose_jax import ops

    score_maps = jnp.asarray(score_maps, jnp.float32)
    if score_maps.ndim != 4 or score_maps.shape[1] != NUM_JOINTS:
        raise ValueError(
            f"prepare_maps: score maps must be (V, {NUM_JOINTS}, h, w), got {score_maps.shape}"
        )
    depth = jnp.asarray(depth)
    if depth.ndim != 3 or depth.shape[0] != score_maps.shape[0]:
        raise ValueError(
            f"prepare_maps: depth must be (V={score_maps.shape[0]}, H, W), got {depth.shape}"
        )
    conf = ops.distance_transform_2d(
        jnp.clip(jnp.nan_to_num(score_maps), 0.0, 1.0), a=config.dt_a, b=config.dt_b
    )
    if jnp.issubdtype(depth.dtype, jnp.integer):
        # Integer depth (MVOR's uint16 mm) is filtered as it is: the filter returns one of
        # the window's readings, so the values equal those of filtering it as float32, and
        # the integer filter is about 3x faster on CPU.
        filt = ops.masked_median_filter(jnp.maximum(depth, 0), size=config.median_size)
    else:
        depth = jnp.where(jnp.isfinite(depth.astype(jnp.float32)), depth.astype(jnp.float32), 0.0)
        filt = ops.masked_median_filter(jnp.maximum(depth, 0.0), size=config.median_size)
    return PreparedMaps(
        conf=jnp.clip(conf, 0.0, 1.0).astype(jnp.float32), depth=jnp.asarray(filt, jnp.float32)
    )


# --------------------------------------------------------------------------- sampling


def _project_views(rig: geometry.Rig, points: jax.Array):
    """Room points (..., 3) → uv (V, ..., 2), z (V, ...) and inside (V, ...) bool."""
    cams = rig.cameras

    def one(cam):
        uv, z = geometry.project(cam, points)
        return uv, z

    uv, z = jax.vmap(one)(cams)
    H, W = rig.image_size
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return uv, z, inside


def _bilinear_take(flat: jax.Array, base, x, y, h: int, w: int):
    """Bilinear lookup in a flattened stack of (h, w) images with coordinates clamped.

    Args:
      flat: (n * h * w,) images, C order.
      base: int offset(s) of the image(s) in ``flat``, broadcastable to ``x``.
      x, y: column and row coordinates (...), any real values (clamped to the grid).

    Returns:
      the four corner values and their weights, each a list of 4 arrays (...).
    """
    x = jnp.clip(x, 0.0, w - 1.0)
    y = jnp.clip(y, 0.0, h - 1.0)
    c0 = jnp.clip(jnp.floor(x), 0, w - 2)
    r0 = jnp.clip(jnp.floor(y), 0, h - 2)
    fx, fy = x - c0, y - r0
    i00 = base + r0.astype(jnp.int32) * w + c0.astype(jnp.int32)
    vals = [jnp.take(flat, i, mode="clip") for i in (i00, i00 + 1, i00 + w, i00 + w + 1)]
    wts = [(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]
    return vals, wts


def _unary_costs_xyz(
    x, y, z, joints: Sequence[int], maps: PreparedMaps, rig: geometry.Rig, config: EnergyConfig
):
    """:func:`_unary_costs` on coordinate arrays x, y, z (Js, ...) (structure of arrays)."""
    joints = np.asarray(tuple(int(j) for j in joints), np.int32)
    Js = joints.shape[0]
    V, J, h, w = maps.conf.shape
    H, W = rig.image_size
    conf_flat = maps.conf.reshape(-1)
    depth_flat = maps.depth.reshape(-1)
    bshape = (Js,) + (1,) * (x.ndim - 1)
    T = rig.cameras.cam_from_world
    f = rig.cameras.focal
    c = rig.cameras.principal

    def view(v, costs):
        conf_cost, depth_cost = costs
        xc = T[v, 0, 0] * x + T[v, 0, 1] * y + T[v, 0, 2] * z + T[v, 0, 3]
        yc = T[v, 1, 0] * x + T[v, 1, 1] * y + T[v, 1, 2] * z + T[v, 1, 3]
        zc = T[v, 2, 0] * x + T[v, 2, 1] * y + T[v, 2, 2] * z + T[v, 2, 3]
        front = zc > config.near_mm
        inv = 1.0 / jnp.where(front, zc, 1.0)
        u = f[v, 0] * xc * inv + c[v, 0]
        vv = f[v, 1] * yc * inv + c[v, 1]
        inside = front & (u >= 0) & (u <= W - 1) & (vv >= 0) & (vv <= H - 1)
        # Confidence of the joint's own part, bilinear in score cells.
        base = ((v * J + joints) * h * w).reshape(bshape)
        vals, wts = _bilinear_take(
            conf_flat,
            base,
            (u - config.offset) / config.stride,
            (vv - config.offset) / config.stride,
            h,
            w,
        )
        conf = sum(a * b for a, b in zip(vals, wts))
        conf_cost = conf_cost + 1.0 - jnp.where(inside, conf, 0.0)
        # Depth over the neighbouring pixels that have a reading.
        vals, wts = _bilinear_take(depth_flat, v * H * W, u, vv, H, W)
        wsum = sum(jnp.where(a > 0, b, 0.0) for a, b in zip(vals, wts))
        dsum = sum(a * b for a, b in zip(vals, wts))  # missing pixels hold 0
        has = inside & (wsum > 1e-6)
        d = dsum / jnp.where(has, wsum, 1.0)
        resid = jnp.minimum(jnp.abs(d - zc) * 1e-3, config.tau_m)
        return conf_cost, depth_cost + jnp.where(has, resid, config.tau_m)

    # A loop over views (not unrolled): its carry is materialised, so consumers of the
    # costs never re-run the sampling (XLA:CPU would otherwise fuse it into each of them).
    zeros = jnp.zeros(jnp.broadcast_shapes(x.shape, y.shape, z.shape), jnp.float32)
    conf_cost, depth_cost = jax.lax.fori_loop(0, V, view, (zeros, zeros))
    return conf_cost, depth_cost


def _unary_costs(
    points: jax.Array,
    joints: Sequence[int],
    maps: PreparedMaps,
    rig: geometry.Rig,
    config: EnergyConfig,
):
    """Per-joint unary costs summed over views (projection without lens distortion).

    Args:
      points: (Js, ..., 3) room-frame mm, axis 0 indexes ``joints``.
      joints: the Js joint ids (static) whose score maps are used.

    Returns:
      conf_cost (Js, ...) = sum_v (1 - conf), depth_cost (Js, ...) metres.
    """
    points = jnp.asarray(points, jnp.float32)
    return _unary_costs_xyz(
        points[..., 0], points[..., 1], points[..., 2], joints, maps, rig, config
    )


def _pair_cost(a: jax.Array, b: jax.Array, mu: jax.Array) -> jax.Array:
    """| ||a - b|| - mu | in metres for mm points (..., 3)."""
    return jnp.abs(jnp.sqrt(jnp.sum(jnp.square(a - b), -1)) - mu) * 1e-3


# --------------------------------------------------------------------------- energy


def energy_terms(
    joints: jax.Array,
    maps: PreparedMaps,
    rig: geometry.Rig,
    part_lengths=None,
    config: EnergyConfig = EnergyConfig(),
) -> dict:
    """The terms of Eq. (2) for one skeleton (no validity handling; see :func:`energy`).

    Args:
      joints: (J, 3) room-frame mm.

    Returns:
      dict with ``conf`` (J,) Phi_conf, ``depth`` (J,) Phi_depth (metres), ``pair`` (9,) Psi
      (metres) per ``TREE_EDGES`` edge.
    """
    joints = jnp.asarray(joints, jnp.float32)
    mu = _check_part_lengths(part_lengths)
    conf, depth = _unary_costs(joints, range(NUM_JOINTS), maps, rig, config)
    par = np.array([p for p, _ in TREE_EDGES])
    chi = np.array([c for _, c in TREE_EDGES])
    pair = _pair_cost(joints[par], joints[chi], mu)
    return dict(conf=conf, depth=depth, pair=pair)


def energy(
    joints: jax.Array,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambdas=(2.0, 0.5),
    part_lengths=None,
    config: EnergyConfig = EnergyConfig(),
) -> jax.Array:
    """E(X) of Eq. (2) for one skeleton (J, 3) room mm → scalar float32 (jittable)."""
    t = energy_terms(joints, maps, rig, part_lengths, config)
    lam = jnp.asarray(lambdas, jnp.float32)
    return lam[0] * jnp.sum(t["conf"]) + lam[1] * jnp.sum(t["depth"]) + jnp.sum(t["pair"])


# --------------------------------------------------------------------------- structure


@dataclasses.dataclass(frozen=True)
class _Tree:
    """Host-side (static) structure of the free-joint forest.

    Free joints are indexed by their slot (position in ``free``); ``slot_parents`` is the
    forest over slots handed to :func:`ops.lattice_tree_min_sum`.
    """

    free: tuple[int, ...]  # free joint ids
    fixed: tuple[int, ...]
    free_edges: tuple[tuple[int, int, int], ...]  # (edge id, parent, child), both free
    folded: tuple[tuple[int, int, int], ...]  # (edge id, fixed joint, free joint)
    const_edges: tuple[int, ...]  # both ends fixed
    slot_parents: tuple[int, ...]  # per slot: slot of its free parent, or -1
    slot_edges: tuple[int, ...]  # per slot: the edge to its free parent, or -1


def _build_tree(fixed: tuple[int, ...]) -> _Tree:
    fixed = tuple(sorted(set(int(f) for f in fixed)))
    free = tuple(j for j in range(NUM_JOINTS) if j not in fixed)
    free_edges, folded, const_edges = [], [], []
    for e, (p, c) in enumerate(TREE_EDGES):
        if p in fixed and c in fixed:
            const_edges.append(e)
        elif p in fixed:
            folded.append((e, p, c))
        elif c in fixed:
            folded.append((e, c, p))
        else:
            free_edges.append((e, p, c))
    slot = {j: n for n, j in enumerate(free)}
    slot_parents, slot_edges = [-1] * len(free), [-1] * len(free)
    for e, p, c in free_edges:
        slot_parents[slot[c]] = slot[p]
        slot_edges[slot[c]] = e
    return _Tree(
        free,
        fixed,
        tuple(free_edges),
        tuple(folded),
        tuple(const_edges),
        tuple(slot_parents),
        tuple(slot_edges),
    )


def label_offsets(k: int, step: float) -> np.ndarray:
    """(k**3, 3) float32 displacements (mm) of a k x k x k cube centred on 0, C order."""
    return np.asarray(ops.cube_offsets(k, step))


# --------------------------------------------------------------------------- stages


def _fixed_constant(X, lam, mu, maps, rig, tree: _Tree, config):
    """Energy terms that no stage changes: fixed joints' unaries, fixed-fixed edges. (B,)"""
    B = X.shape[-1]
    const = jnp.zeros((B,), jnp.float32)
    if tree.fixed:
        fixed = np.array(tree.fixed)
        fconf, fdepth = _unary_costs_xyz(
            X[fixed, 0], X[fixed, 1], X[fixed, 2], tree.fixed, maps, rig, config
        )
        const = const + jnp.sum(lam[0] * fconf + lam[1] * fdepth, axis=0)
    for e in tree.const_edges:
        p, c = TREE_EDGES[e]
        const = const + _pair_cost(X[p].T, X[c].T, mu[e])
    return const


def _free_unaries(X, lam, mu, disp, maps, rig, tree: _Tree, config):
    """Unary costs (Jf, L, B) of every label of every free joint, folded edges included."""
    free = np.array(tree.free)
    px, py, pz = (X[free, a][:, None, :] + disp[None, :, a, None] for a in range(3))  # (Jf, L, B)
    conf, depth = _unary_costs_xyz(px, py, pz, tree.free, maps, rig, config)
    U = lam[0] * conf + lam[1] * depth
    slot = {j: n for n, j in enumerate(tree.free)}
    for e, fj, j in tree.folded:
        n = slot[j]
        dist = jnp.sqrt(
            jnp.square(px[n] - X[fj, 0])
            + jnp.square(py[n] - X[fj, 1])
            + jnp.square(pz[n] - X[fj, 2])
        )
        U = U.at[n].add(jnp.abs(dist - mu[e]) * 1e-3)
    return U


def _pair_tables(X, mu, k: int, step, tree: _Tree):
    """Pair costs (Jf, (2k-1)**3, B) over label differences for every free slot's edge.

    Row c is | ||(X_p - X_c) + d * step|| - mu_e | / 1000 for every per-axis label difference
    d = (parent - child) in [-(k-1), k-1]**3 (C order); rows of roots are zeros.
    """
    K = 2 * k - 1
    free = np.array(tree.free)
    par = np.array([free[p] if p >= 0 else free[c] for c, p in enumerate(tree.slot_parents)])
    is_edge = np.array([e >= 0 for e in tree.slot_edges])
    mu_slot = mu[np.maximum(np.array(tree.slot_edges), 0)] * jnp.asarray(is_edge, jnp.float32)
    # Label differences (parent - child) in [-(k-1), k-1]**3: the offsets of a K-cube.
    dgrid = ops.cube_offsets(K, 1.0) * step  # (K**3, 3)
    base = X[par] - X[free]  # (Jf, 3, B)
    sq = sum(jnp.square(base[:, a, None, :] + dgrid[None, :, a, None]) for a in range(3))
    tables = jnp.abs(jnp.sqrt(sq) - mu_slot[:, None, None]) * 1e-3
    return jnp.where(jnp.asarray(is_edge)[:, None, None], tables, 0.0)


def _stage(
    X: jax.Array,
    lam: jax.Array,
    mu: jax.Array,
    maps: PreparedMaps,
    rig: geometry.Rig,
    k: int,
    step,
    tree: _Tree,
    config: EnergyConfig,
    const: jax.Array,
):
    """One exact label-cube stage for a batch.

    The free joints form a forest (the fixed neck's edges fold into the shoulders'
    unaries); :func:`ops.lattice_tree_min_sum` solves it exactly over all ``k**3`` labels.

    Args:
      X: (J, 3, B) current joints, mm, batch minor.
      lam: (2, B).
      step: label spacing, mm (static or traced).
      const: (B,) :func:`_fixed_constant`.

    Returns:
      new X (J, 3, B) and the stage's minimum energy (B,).
    """
    disp = ops.cube_offsets(k, 1.0) * step  # (L, 3), the label order of ops.lattice
    free = np.array(tree.free)
    U = _free_unaries(X, lam, mu, disp, maps, rig, tree, config)  # (Jf, L, B)
    tables = _pair_tables(X, mu, k, step, tree)
    emin, lab = ops.lattice_tree_min_sum(U, tables, tree.slot_parents, k)
    new_free = X[free] + jnp.moveaxis(disp[lab], -1, 1)  # (Jf, 3, B)
    return X.at[free].set(new_free), const + emin


def _initialise(joints: jax.Array, valid: jax.Array):
    """Fills missing joints (module docstring). joints (B, J, 3), valid (B, J) → same + flags."""
    valid = valid & jnp.all(jnp.isfinite(joints), -1)
    X = jnp.where(valid[..., None], joints, 0.0)
    any_valid = jnp.any(valid, -1)
    mean_all = jnp.sum(X, 1) / jnp.maximum(jnp.sum(valid, -1), 1)[:, None]
    sh = valid[:, [LSHO, RSHO]]
    sh_mean = (
        jnp.sum(X[:, [LSHO, RSHO]] * sh[..., None], 1) / jnp.maximum(jnp.sum(sh, -1), 1)[:, None]
    )
    neck_fill = jnp.where(
        jnp.any(sh, -1)[:, None], sh_mean, jnp.where(valid[:, HEAD, None], X[:, HEAD], mean_all)
    )
    X = X.at[:, NECK].set(jnp.where(valid[:, NECK, None], X[:, NECK], neck_fill))
    for p, c in TREE_EDGES:  # top-down order
        X = X.at[:, c].set(jnp.where(valid[:, c, None], X[:, c], X[:, p]))
    return X, ~valid, any_valid


def _refine_core(
    joints, valid, maps, rig, lambdas, mu, *, schedule, config, fixed, polish_steps, polish_lr
):
    """Batched refinement. joints (B, J, 3), valid (B, J), lambdas (B, 2)."""
    tree = _build_tree(fixed)
    B = joints.shape[0]
    X0, initialized, any_valid = _initialise(jnp.asarray(joints, jnp.float32), valid)
    energy_fn = lambda x, l: energy(x, maps, rig, l, mu, config)
    e_init = jax.vmap(energy_fn)(X0, lambdas)
    # Seen by a view: a valid joint projecting inside some image.
    _, z, inside = _project_views(rig, X0)  # (V, B, J)
    ok_joint = valid & jnp.all(jnp.isfinite(joints), -1)
    seen = jnp.any(inside & (z > config.near_mm) & ok_joint[None], axis=(0, 2))
    active = any_valid & seen

    X = jnp.moveaxis(X0, 0, -1)  # (J, 3, B)
    lam = lambdas.T  # (2, B)
    const = _fixed_constant(X, lam, mu, maps, rig, tree, config)
    stage_e = []
    # Stages are unrolled: a lax.scan over equal-k stages (one traced body, faster to
    # compile) gave wrong backtracking under an outer jax.vmap in jax 0.10.2.
    for k, step in schedule:
        X, e = _stage(X, lam, mu, maps, rig, k, step, tree, config, const)
        stage_e.append(e)
    Xd = jnp.moveaxis(X, -1, 0)
    e_disc = stage_e[-1]

    if polish_steps > 0:
        free_mask = jnp.zeros((NUM_JOINTS, 1), jnp.float32).at[np.array(tree.free)].set(1.0)
        Xp, ep = jax.vmap(
            lambda x, l: _polish(x, l, free_mask, maps, rig, mu, config, polish_steps, polish_lr)
        )(Xd, lambdas)
        e_disc_direct = jax.vmap(energy_fn)(Xd, lambdas)
        keep = ep < e_disc_direct
        X_final = jnp.where(keep[:, None, None], Xp, Xd)
        e_final = jnp.where(keep, ep, e_disc)
    else:
        keep = jnp.zeros((B,), bool)
        X_final, e_final = Xd, e_disc

    X_out = jnp.where(active[:, None, None], X_final, X0)
    e_out = jnp.where(active, e_final, e_init)
    stage_out = jnp.where(active[:, None], jnp.stack(stage_e, -1), e_init[:, None])
    return RefineResult(
        joints=X_out,
        energy=e_out,
        initial_energy=e_init,
        stage_energies=stage_out,
        discrete_energy=jnp.where(active, e_disc, e_init),
        polished=keep & active,
        initialized=initialized,
        in_view=active,
    )


def _polish(x, lam, free_mask, maps, rig, mu, config, steps, lr):
    """Adam on the continuous energy over the free joints; returns the best iterate."""
    tx = optax.adam(lr)
    f = lambda d: energy(x + free_mask * d, maps, rig, lam, mu, config)
    d0 = jnp.zeros_like(x)
    state0 = tx.init(d0)
    e0 = f(d0)

    def body(carry, _):
        d, st, best_d, best_e = carry
        e, g = jax.value_and_grad(f)(d)
        better = e < best_e
        best_d = jnp.where(better, d, best_d)
        best_e = jnp.where(better, e, best_e)
        g = jnp.nan_to_num(g)
        upd, st = tx.update(g, st, d)
        d = optax.apply_updates(d, upd)
        return (d, st, best_d, best_e), None

    (d, _, best_d, best_e), _ = jax.lax.scan(body, (d0, state0, d0, e0), None, length=steps)
    e_last = f(d)
    best_d = jnp.where(e_last < best_e, d, best_d)
    best_e = jnp.minimum(e_last, best_e)
    return x + free_mask * best_d, best_e


_STATIC = ("schedule", "config", "fixed", "polish_steps", "polish_lr")
_refine_jit = jax.jit(_refine_core, static_argnames=_STATIC)


# --------------------------------------------------------------------------- public API


def _prep_inputs(joints, valid, maps, rig, lambdas, part_lengths, schedule, batch_ndim):
    joints = jnp.asarray(joints, jnp.float32)
    if joints.ndim != batch_ndim + 2 or joints.shape[-2:] != (NUM_JOINTS, 3):
        want = "(J, 3)" if batch_ndim == 0 else "(N, J, 3)"
        raise ValueError(f"refine: joints must be {want} with J={NUM_JOINTS}, got {joints.shape}")
    valid = jnp.asarray(valid, bool)
    if valid.shape != joints.shape[:-1]:
        raise ValueError(
            f"refine: valid shape {valid.shape} does not match joints {joints.shape[:-1]}"
        )
    _check_maps(maps, rig)
    lam = _check_lambdas(lambdas)
    mu = _check_part_lengths(part_lengths)
    sched = _check_schedule(schedule)
    return joints, valid, lam, mu, sched


def refine_batch(
    joints,
    valid,
    maps: PreparedMaps,
    rig: geometry.Rig,
    lambdas=(2.0, 0.5),
    *,
    part_lengths=None,
    schedule=PAPER_SCHEDULE,
    config: EnergyConfig = EnergyConfig(),
    fixed: tuple[int, ...] = FIXED_JOINTS,
    polish_steps: int = 0,
    polish_lr: float = 2.0,
) -> RefineResult:
    """Refines N skeletons of one frame in one jitted call (the fast path).

    Args:
      joints: (N, J, 3) initial joints, room frame, mm.
      valid: (N, J) bool.
      maps: :func:`prepare_maps` of the frame.
      rig: the frame's cameras (V views matching the maps).
      lambdas: (2,) shared, or (N, 2) per skeleton, (lambda1, lambda2) >= 0.
      part_lengths: (9,) mean part lengths mm per ``TREE_EDGES`` edge
        (default :data:`DEFAULT_PART_LENGTHS_MM`; pass :func:`mean_part_lengths` of the
        training data).
      schedule: ((k, step_mm), ...) label cubes, coarse to fine.
      config: energy settings.
      fixed: joints kept in place (default head and neck).
      polish_steps: Adam steps of the continuous final stage (0 = off).
      polish_lr: Adam learning rate, mm per step.

    Returns:
      :class:`RefineResult` with leading axis N.
    """
    joints, valid, lam, mu, sched = _prep_inputs(
        joints, valid, maps, rig, lambdas, part_lengths, schedule, 1
    )
    N = joints.shape[0]
    if lam.ndim == 1:
        lam = jnp.broadcast_to(lam, (N, 2))
    if lam.shape != (N, 2):
        raise ValueError(f"refine: lambdas must be (2,) or (N={N}, 2), got {lam.shape}")
    if N == 0:
        raise ValueError("refine: no skeletons (N = 0)")
    return _refine_jit(
        joints,
        valid,
        maps,
        rig,
        lam,
        mu,
        schedule=sched,
        config=config,
        fixed=tuple(fixed),
        polish_steps=int(polish_steps),
        polish_lr=float(polish_lr),
    )


def refine_grid(
    joints, valid, maps: PreparedMaps, rig: geometry.Rig, lambda_grid, **kwargs
) -> RefineResult:
    """Refines N skeletons for every (lambda1, lambda2) of a grid (G, 2) in one jitted call.

    The G x N problems are solved as one batch (equal to ``jax.vmap`` over the grid).

    Returns a :class:`RefineResult` with leading axes (G, N). Keyword arguments as in
    :func:`refine_batch`.
    """
    grid = _check_lambdas(lambda_grid)
    if grid.ndim != 2:
        raise ValueError(f"refine_grid: lambda_grid must be (G, 2), got {grid.shape}")
    joints = jnp.asarray(joints, jnp.float32)
    _prep_inputs(
        joints,
        valid,
        maps,
        rig,
        grid[0] if grid.shape[0] else (0.0, 0.0),
        kwargs.get("part_lengths"),
        kwargs.get("schedule", PAPER_SCHEDULE),
        1,
    )
    return _refine_grid_jit(
        joints,
        jnp.asarray(valid, bool),
        maps,
        rig,
        grid,
        _check_part_lengths(kwargs.get("part_lengths")),
        schedule=_check_schedule(kwargs.get("schedule", PAPER_SCHEDULE)),
        config=kwargs.get("config", EnergyConfig()),
        fixed=tuple(kwargs.get("fixed", FIXED_JOINTS)),
        polish_steps=int(kwargs.get("polish_steps", 0)),
        polish_lr=float(kwargs.get("polish_lr", 2.0)),
    )


def _grid_core(joints, valid, maps, rig, grid, mu, **static):
    # The grid is folded into the skeleton batch, the solver's vectorised (minor) axis: the
    # same result as jax.vmap over lambda (tested), but every min-plus step then works on
    # G * N problems at once instead of G stacked copies of N.
    G, N = grid.shape[0], joints.shape[0]
    out = _refine_core(
        jnp.tile(joints, (G, 1, 1)),
        jnp.tile(valid, (G, 1)),
        maps,
        rig,
        jnp.repeat(grid, N, axis=0),
        mu,
        **static,
    )
    return jax.tree.map(lambda a: a.reshape((G, N) + a.shape[1:]), out)


_refine_grid_jit = jax.jit(_grid_core, static_argnames=_STATIC)


def refine_prepared(
    joints, valid, maps: PreparedMaps, rig: geometry.Rig, lambdas=(2.0, 0.5), **kwargs
) -> RefineResult:
    """One skeleton (J, 3) with prepared maps; pure and vmappable (see :func:`refine_batch`)."""
    joints, valid, lam, mu, sched = _prep_inputs(
        joints,
        valid,
        maps,
        rig,
        lambdas,
        kwargs.get("part_lengths"),
        kwargs.get("schedule", PAPER_SCHEDULE),
        0,
    )
    if lam.shape != (2,):
        raise ValueError(f"refine: lambdas must be (2,) for one skeleton, got {lam.shape}")
    out = _refine_jit(
        joints[None],
        valid[None],
        maps,
        rig,
        lam[None],
        mu,
        schedule=sched,
        config=kwargs.get("config", EnergyConfig()),
        fixed=tuple(kwargs.get("fixed", FIXED_JOINTS)),
        polish_steps=int(kwargs.get("polish_steps", 0)),
        polish_lr=float(kwargs.get("polish_lr", 2.0)),
    )
    return jax.tree.map(lambda x: x[0], out)


def refine(
    joints,
    valid,
    score_maps,
    depth,
    rig: geometry.Rig,
    lambdas=(2.0, 0.5),
    *,
    part_lengths=None,
    schedule=PAPER_SCHEDULE,
    config: EnergyConfig = EnergyConfig(),
    fixed: tuple[int, ...] = FIXED_JOINTS,
    polish_steps: int = 0,
    polish_lr: float = 2.0,
) -> RefineResult:
    """Refines one skeleton from raw score maps and depth (team interface; jittable).

    Args:
      joints: (J, 3) room frame, mm.
      valid: (J,) bool.
      score_maps: (V, J, h, w) detector scores in [0, 1] at ``config.stride``.
      depth: (V, H, W) depth, mm, 0 = no reading.
      rig: V cameras.
      lambdas: (2,) (lambda1, lambda2) >= 0.
      Other arguments as in :func:`refine_batch`.

    Returns:
      :class:`RefineResult` without batch axes. For many skeletons of a frame, call
      :func:`prepare_maps` once and :func:`refine_batch`.
    """
    maps = prepare_maps(score_maps, depth, config)
    return refine_prepared(
        joints,
        valid,
        maps,
        rig,
        lambdas,
        part_lengths=part_lengths,
        schedule=schedule,
        config=config,
        fixed=fixed,
        polish_steps=polish_steps,
        polish_lr=polish_lr,
    )
