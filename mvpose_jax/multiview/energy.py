"""The refinement's energy (paper Eq. 2): prepared maps, unary and pair costs, part lengths."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry, ops
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.skeleton import NUM_JOINTS, TREE_EDGES

__all__ = [
    "DEFAULT_ENERGY_CONFIG",
    "DEFAULT_PART_LENGTHS_MM",
    "PAPER_LAMBDAS",
    "EnergyConfig",
    "PreparedMaps",
    "energy",
    "energy_terms",
    "mean_part_lengths",
    "prepare_maps",
]

_NUM_EDGES = len(TREE_EDGES)
#: the paper's weights (λ1, λ2) of the depth and the pairwise terms in Eq. (2).
PAPER_LAMBDAS: tuple[float, float] = (2.0, 0.5)


@dataclasses.dataclass(frozen=True)
class EnergyConfig:
    """Static (hashable) settings of the energy (docs/refine.md defines the terms).

    Attributes:
      stride: score-map stride in original-image pixels.
      offset: original-image pixel coordinate of the centre of score cell 0.
      dt_a: (ay, ax) quadratic coefficients of the distance transform, per cell**2; used
        when ``dt_reach_px`` is 0.
      dt_b: (by, bx) linear coefficients of the distance transform, per cell.
      dt_reach_px: > 0: the distance transform's reach in original-image pixels, whatever
        the stride: a score of 1 at a cell gives confidence 1 - (d / reach)**2 at d pixels
        from it (``dt_a = (stride / reach)**2``).
      tau_m: truncation of the depth residual, metres. "symmetric": on both sides, and the
        cost of missing depth. "visibility": on the occluded side only (a point that far
        behind the observed surface may be hidden by it).
      depth_mode: "symmetric" (the paper's ``min(|D - Z|, tau)``, missing depth and views
        that do not see the point cost tau) or "visibility": a point in front of the
        observed surface, in space the sensor saw empty, costs ``min(D - Z, free_cap_m)``;
        one behind it ``min(Z - D, tau_m)``; missing depth and views that do not see the
        point cost ``depth_missing_m``.
      free_cap_m: "visibility": cap of the free-space residual, metres.
      depth_missing_m: "visibility": cost of a view without a depth reading at the point
        (or into which it does not project), metres.
      joint_depth_mm: how far behind the observed surface a joint is expected to lie, mm
        (0 for joints annotated on the depth surface, as MVOR's; a joint centre lies a limb's
        radius, a few centimetres, behind it); the depth residual is measured from there.
      occlusion_m: > 0 ("visibility" only): a view whose observed surface lies more than
        this in front of the point is occluded there: it gives no confidence evidence (the
        confidence term takes its no-evidence value 1, as outside the image), so another
        person's or object's detections in front never pull the joint.
      near_mm: points closer than this in front of a camera count as outside that view.
      median_size: side of the masked median filter applied to depth, pixels.
    """

    stride: float = 8.0
    offset: float = CELL_OFFSET
    dt_a: tuple[float, float] = (0.01, 0.01)
    dt_b: tuple[float, float] = (0.0, 0.0)
    dt_reach_px: float = 0.0
    tau_m: float = 0.3
    depth_mode: str = "symmetric"
    free_cap_m: float = 1.0
    depth_missing_m: float = 0.3
    occlusion_m: float = 0.0
    joint_depth_mm: float = 0.0
    near_mm: float = 100.0
    median_size: int = 7

    def __post_init__(self):
        if self.depth_mode not in ("symmetric", "visibility"):
            raise ValueError(
                f"EnergyConfig: depth_mode must be 'symmetric' or 'visibility', "
                f"got {self.depth_mode!r}"
            )
        if not self.dt_reach_px >= 0 or not self.stride > 0:
            raise ValueError(
                f"EnergyConfig: dt_reach_px must be >= 0 and stride > 0, got "
                f"{self.dt_reach_px}, {self.stride}"
            )
        for name in ("tau_m", "free_cap_m", "depth_missing_m", "occlusion_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"EnergyConfig: {name} must be >= 0, got {getattr(self, name)}")

    def dt_coefficients(self) -> tuple[float, float]:
        """(ay, ax) of the distance transform per cell**2."""
        if self.dt_reach_px > 0:
            a = (float(self.stride) / float(self.dt_reach_px)) ** 2
            return (a, a)
        return tuple(float(x) for x in self.dt_a)


#: the energy settings used when none are given (score maps at the detector's stride 8).
DEFAULT_ENERGY_CONFIG = EnergyConfig()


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


# --------------------------------------------------------------------------- validation


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_part_lengths(part_lengths) -> jax.Array:
    if part_lengths is None:
        part_lengths = DEFAULT_PART_LENGTHS_MM
    mu = jnp.asarray(part_lengths, jnp.float32)
    if mu.shape != (_NUM_EDGES,):
        raise ValueError(
            f"refine: part_lengths must have shape ({_NUM_EDGES},) (one per "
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
    out = np.zeros(_NUM_EDGES, np.float32)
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
        jnp.clip(jnp.nan_to_num(score_maps), 0.0, 1.0), a=config.dt_coefficients(), b=config.dt_b
    )
    if jnp.issubdtype(depth.dtype, jnp.integer):
        # Integer depth (MVOR's uint16 mm) is filtered as it is: the filter returns one of
        # the window's readings, so the values equal those of filtering it as float32, and
        # the integer filter is faster on CPU (docs/refine.md).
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
    inside = geometry.in_image_bounds(u, v, W, H)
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
        inside = front & geometry.in_image_bounds(u, vv, W, H)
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
        # Depth over the neighbouring pixels that have a reading.
        vals, wts = _bilinear_take(depth_flat, v * H * W, u, vv, H, W)
        wsum = sum(jnp.where(a > 0, b, 0.0) for a, b in zip(vals, wts))
        dsum = sum(a * b for a, b in zip(vals, wts))  # missing pixels hold 0
        has = inside & (wsum > 1e-6)
        d = dsum / jnp.where(has, wsum, 1.0)
        if config.joint_depth_mm:
            d = d + config.joint_depth_mm
        if config.depth_mode == "symmetric":
            seen = inside
            resid = jnp.minimum(jnp.abs(d - zc) * 1e-3, config.tau_m)
            missing = config.tau_m
        else:
            behind = (zc - d) * 1e-3  # > 0: the point lies behind the observed surface
            seen = inside & ~(has & (behind > config.occlusion_m)) if config.occlusion_m else inside
            resid = jnp.where(
                behind < 0,
                jnp.minimum(-behind, config.free_cap_m),
                jnp.minimum(behind, config.tau_m),
            )
            missing = config.depth_missing_m
        conf_cost = conf_cost + 1.0 - jnp.where(seen, conf, 0.0)
        return conf_cost, depth_cost + jnp.where(has, resid, missing)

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
    lambdas=PAPER_LAMBDAS,
    part_lengths=None,
    config: EnergyConfig = EnergyConfig(),
) -> jax.Array:
    """E(X) of Eq. (2) for one skeleton (J, 3) room mm → scalar float32 (jittable)."""
    t = energy_terms(joints, maps, rig, part_lengths, config)
    lam = jnp.asarray(lambdas, jnp.float32)
    return lam[0] * jnp.sum(t["conf"]) + lam[1] * jnp.sum(t["depth"]) + jnp.sum(t["pair"])
