"""Joint-level re-association across views: 3D hypotheses for the refinement's label sets.

The refinement's label cube reaches a few decimetres around the fused joint, but a joint a
single view took from a neighbour, the table or the background is often more than 50 cm
off. Other views usually do see that joint: their score maps' local maxima for the part
are evidence the chain would otherwise throw away after the single-view stage. This module
turns them into 3D hypotheses, once per frame and in one vectorised pass:

* the peaks: per view and part, the ``peaks`` largest 3 x 3 local maxima of the
  distance-transformed confidence maps (:class:`~mvpose_jax.multiview.energy.PreparedMaps`,
  what the energy itself reads) at or above ``min_score``;
* lifts: every peak back-projected with its view's (median-filtered) depth, moved
  ``joint_depth_mm`` behind the observed surface as the energy expects a joint;
* triangulations: every pair of peaks of the same part in two views whose rays pass within
  ``max_ray_gap_mm`` of each other, in front of both cameras (the midpoint of the rays'
  closest points);
* each scored by its multi-view evidence, Σ_v conf_v (the energy's confidence of the part
  at that point, summed over views, independent of λ), and thinned by a greedy 3D
  non-maximum suppression (``nms_mm``).

Per skeleton and free joint, :func:`select_hypotheses` keeps the ``hypotheses`` best-scored
pool points within a radius set by the body: ``radius_factor`` times the summed mean part
lengths of the chain from the joint's nearest fixed ancestor (the neck for every free joint
by default), around that ancestor. Slots beyond the available hypotheses are padded and
flagged invalid; the solver gives them an infinite unary, so they are never chosen.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax import geometry
from mvpose_jax.multiview.energy import EnergyConfig, PreparedMaps, _unary_costs_xyz
from mvpose_jax.ops.nms import greedy_suppression
from mvpose_jax.skeleton import PARENTS, TREE_EDGES

__all__ = [
    "AssociationSettings",
    "HypothesisPool",
    "anchor_structure",
    "from_config",
    "hypothesis_pool",
    "select_hypotheses",
]


@dataclasses.dataclass(frozen=True)
class AssociationSettings:
    """How the refinement's first stage builds its extra labels (compile-time constants).

    Attributes:
      hypotheses: H, 3D hypotheses per free joint added to the first stage's cube.
      peaks: K, local maxima of each view's confidence map kept per part.
      min_score: confidence floor of a peak, in [0, 1].
      radius_factor: hypotheses lie within this factor times the summed mean part lengths
        from the joint's nearest fixed ancestor (around that ancestor).
      triangulate: also triangulate peak pairs of two views (else lifts only).
      max_ray_gap_mm: two peaks' rays must pass this close to triangulate.
      nms_mm: a pool point this close to a better-scored one of the same part is dropped.
    """

    hypotheses: int = 16
    peaks: int = 8
    min_score: float = 0.3
    radius_factor: float = 1.0
    triangulate: bool = True
    max_ray_gap_mm: float = 150.0
    nms_mm: float = 80.0

    def __post_init__(self):
        for name in ("hypotheses", "peaks"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
                raise ValueError(f"AssociationSettings: {name} must be an int >= 1, got {v!r}")
        if not 0.0 <= float(self.min_score) <= 1.0:
            raise ValueError(
                f"AssociationSettings: min_score must be in [0, 1], got {self.min_score}"
            )
        for name in ("radius_factor", "max_ray_gap_mm"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"AssociationSettings: {name} must be finite and > 0, got {v}")
        if not float(self.nms_mm) >= 0:
            raise ValueError(f"AssociationSettings: nms_mm must be >= 0, got {self.nms_mm}")


def from_config(values) -> AssociationSettings | None:
    """:class:`AssociationSettings` of a config mapping (its fields and ``enabled``), or
    None when it is empty or ``enabled`` is False (ValueError for an unknown key)."""
    values = dict(values or {})
    if not values or not values.pop("enabled", True):
        return None
    names = {f.name for f in dataclasses.fields(AssociationSettings)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"association: unknown settings {unknown} (known: {sorted(names)})")
    kinds = {"hypotheses": int, "peaks": int, "triangulate": bool}
    return AssociationSettings(**{k: kinds.get(k, float)(v) for k, v in values.items()})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HypothesisPool:
    """A frame's 3D hypotheses per part (Jp parts, M pool points).

    Attributes:
      points: (Jp, M, 3) room frame, mm.
      score: (Jp, M) Σ_v conf_v of the part at the point; -inf where not kept.
      keep: (Jp, M) bool, valid and not suppressed.
      kind: (M,) int32, 0 = lift, 1 = triangulation (the same for every part).
    """

    points: jax.Array
    score: jax.Array
    keep: jax.Array
    kind: jax.Array


def _max3x3(x: jax.Array) -> jax.Array:
    """3 x 3 max-pool of (..., h, w) with the map's own cells only (edges: fewer)."""
    pad = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)], constant_values=-jnp.inf)
    h, w = x.shape[-2:]
    out = x
    for dr, dc in itertools.product(range(3), range(3)):
        out = jnp.maximum(out, pad[..., dr : dr + h, dc : dc + w])
    return out


def _peaks(conf: jax.Array, k: int, min_score: float):
    """Top-k 3 x 3 local maxima of (V, Jp, h, w): values, cells (c, r) and validity (V, Jp, k)."""
    V, Jp, h, w = conf.shape
    peak = jnp.where(conf >= _max3x3(conf), conf, -1.0).reshape(V, Jp, h * w)
    k = min(k, h * w)
    vals, idx = jax.lax.top_k(peak, k)
    r, c = idx // w, idx % w
    return vals, c.astype(jnp.float32), r.astype(jnp.float32), vals >= max(min_score, 1e-6)


def hypothesis_pool(
    maps: PreparedMaps,
    rig: geometry.Rig,
    parts,
    config: EnergyConfig,
    settings: AssociationSettings,
) -> HypothesisPool:
    """The frame's lifted and triangulated peaks of every part in ``parts`` (jittable).

    Args:
      maps: the frame's prepared maps (V views).
      rig: the V cameras.
      parts: static sequence of Jp part ids.
      config: the energy's reading of the maps (stride, offset, joint depth, near plane).
      settings: :class:`AssociationSettings`.

    Returns:
      :class:`HypothesisPool` with M = V K + [V (V - 1) / 2] K² points per part
      (K = ``settings.peaks``; no triangulations when ``settings.triangulate`` is False).
    """
    parts = tuple(int(j) for j in parts)
    V = rig.num_views
    H, W = rig.image_size
    conf = maps.conf[:, np.array(parts)]  # (V, Jp, h, w)
    vals, c, r, ok = _peaks(conf, int(settings.peaks), float(settings.min_score))
    u = config.stride * c + config.offset
    v = config.stride * r + config.offset
    cams = rig.cameras
    f, pp = cams.focal, cams.principal  # (V, 2)
    # Rays in the camera frame with unit z (a ray parameter is then the camera-frame depth).
    xn = (u - pp[:, 0, None, None]) / f[:, 0, None, None]
    yn = (v - pp[:, 1, None, None]) / f[:, 1, None, None]
    world_from_cam = geometry.invert_rigid(cams.cam_from_world)  # (V, 4, 4)
    Rw, origin = world_from_cam[:, :3, :3], world_from_cam[:, :3, 3]
    ray = jnp.einsum("vab,vjkb->vjka", Rw, jnp.stack([xn, yn, jnp.ones_like(xn)], -1))
    # Lifts: the depth at the peak's pixel (nearest), the joint behind the surface.
    ui = jnp.clip(jnp.round(u), 0, W - 1).astype(jnp.int32)
    vi = jnp.clip(jnp.round(v), 0, H - 1).astype(jnp.int32)
    d = maps.depth[jnp.arange(V)[:, None, None], vi, ui]  # (V, Jp, K)
    z = d + config.joint_depth_mm
    lift = origin[:, None, None, :] + ray * z[..., None]
    lift_ok = ok & (d > 0) & (z > config.near_mm)
    pts = [jnp.moveaxis(lift, 0, 1).reshape(len(parts), -1, 3)]  # (Jp, V K, 3)
    oks = [jnp.moveaxis(lift_ok, 0, 1).reshape(len(parts), -1)]
    kinds = [np.zeros(V * vals.shape[-1], np.int32)]
    if settings.triangulate and V > 1:
        for a, b in itertools.combinations(range(V), 2):
            mid, tri_ok = _triangulate_pair(
                (origin[a], ray[a], ok[a]), (origin[b], ray[b], ok[b]), config, settings
            )
            pts.append(mid.reshape(len(parts), -1, 3))
            oks.append(tri_ok.reshape(len(parts), -1))
            kinds.append(np.ones(tri_ok.shape[1] * tri_ok.shape[2], np.int32))
    points = jnp.concatenate(pts, 1)
    valid = jnp.concatenate(oks, 1) & jnp.all(jnp.isfinite(points), -1)
    points = jnp.where(valid[..., None], points, 0.0)
    # Multi-view evidence of the part at each point: what the energy's confidence sees.
    cost, _ = _unary_costs_xyz(
        points[..., 0], points[..., 1], points[..., 2], parts, maps, rig, config
    )
    score = jnp.where(valid, V - cost, -jnp.inf)
    keep = _nms(points, score, float(settings.nms_mm))
    return HypothesisPool(
        points=points,
        score=jnp.where(keep, score, -jnp.inf),
        keep=keep,
        kind=jnp.asarray(np.concatenate(kinds)),
    )


def _triangulate_pair(view_a, view_b, config: EnergyConfig, settings: AssociationSettings):
    """Every peak pair of two views triangulated: the mid-point of the closest points of
    their rays, and whether it stands (both peaks valid, in front of both cameras, rays
    closer than ``settings.max_ray_gap_mm``). Each view is (origin (3,), rays (Jp, K, 3)
    with unit camera-frame z, peak validity (Jp, K)); returns ((Jp, K, K, 3), (Jp, K, K))."""
    (oa, ray_a, ok_a), (ob, ray_b, ok_b) = view_a, view_b
    ra, rb = ray_a[:, :, None, :], ray_b[:, None, :, :]  # (Jp, K, 1, 3), (Jp, 1, K, 3)
    w0 = oa - ob
    aa, bb, cc = (ra * ra).sum(-1), (ra * rb).sum(-1), (rb * rb).sum(-1)
    dd, ee = (ra * w0).sum(-1), (rb * w0).sum(-1)
    den = aa * cc - bb * bb
    good = den > 1e-9 * aa * cc
    den = jnp.where(good, den, 1.0)
    s = (bb * ee - cc * dd) / den  # depth along view a's ray (camera-frame z)
    t = (aa * ee - bb * dd) / den
    p, q = oa + ra * s[..., None], ob + rb * t[..., None]
    gap = jnp.sqrt(jnp.sum(jnp.square(p - q), -1))
    tri_ok = (
        good
        & ok_a[:, :, None]
        & ok_b[:, None, :]
        & (s > config.near_mm)
        & (t > config.near_mm)
        & (gap < settings.max_ray_gap_mm)
    )
    return 0.5 * (p + q), tri_ok


def _nms(points: jax.Array, score: jax.Array, radius: float) -> jax.Array:
    """Greedy 3D non-maximum suppression per part: (Jp, M, 3), (Jp, M) → keep (Jp, M):
    a point is kept when no kept point of a higher score (ties: lower index) lies within
    ``radius`` (:func:`mvpose_jax.ops.greedy_suppression`)."""
    valid = jnp.isfinite(score)
    if radius <= 0:
        return valid
    order = jnp.argsort(-jnp.where(valid, score, -jnp.inf), axis=1, stable=True)
    p = jnp.take_along_axis(points, order[..., None], 1)
    ok = jnp.take_along_axis(valid, order, 1)
    # (Jp, M, M) squared distances, one coordinate plane at a time (a trailing axis of 3
    # would make the reduction strided, several times slower on CPU)
    x, y, z = (p[..., a] for a in range(3))
    dx, dy, dz = (c[:, :, None] - c[:, None, :] for c in (x, y, z))
    d2 = dx * dx + dy * dy + dz * dz
    keep_sorted = greedy_suppression(ok, d2 < radius * radius)
    rows = jnp.arange(order.shape[0])[:, None]
    return jnp.zeros_like(keep_sorted).at[rows, order].set(keep_sorted)  # back to input order


def anchor_structure(fixed, free, part_lengths) -> tuple[np.ndarray, jax.Array]:
    """Per free joint: its anchor joint and the summed mean part lengths (mm) to it.

    The anchor is the nearest fixed ancestor in the inference tree; a joint without one is
    its own anchor at the length of the edge to its parent (its first child's for the root).

    Args:
      fixed, free: static joint ids.
      part_lengths: (9,) mm per ``TREE_EDGES`` edge (may be traced).

    Returns:
      (Jf,) int anchor ids (host) and (Jf,) float32 chain lengths.
    """
    fixed = set(int(j) for j in fixed)
    edge_of_child = {c: e for e, (_, c) in enumerate(TREE_EDGES)}
    first_child = {}
    for e, (p, _) in enumerate(TREE_EDGES):
        first_child.setdefault(p, e)
    anchors, lengths = [], []
    mu = jnp.asarray(part_lengths, jnp.float32)
    for j in free:
        chain, a = [], int(j)
        while a not in fixed and PARENTS[a] >= 0:
            chain.append(edge_of_child[a])
            a = int(PARENTS[a])
        if a in fixed:
            anchors.append(a)
            lengths.append(sum(mu[e] for e in chain))
        else:  # no fixed ancestor: around the joint itself
            anchors.append(int(j))
            e = edge_of_child.get(int(j), first_child.get(int(j), 0))
            lengths.append(mu[e])
    return np.asarray(anchors, np.int32), jnp.stack(lengths)


def select_hypotheses(
    pool: HypothesisPool,
    anchors_xyz: jax.Array,
    radius: jax.Array,
    count: int,
):
    """The ``count`` best-scored pool points of each free joint within ``radius`` of its anchor.

    Args:
      pool: :func:`hypothesis_pool` of the free joints (Jf parts, M points).
      anchors_xyz: (Jf, 3, B) the anchors' positions per skeleton (batch minor), mm.
      radius: (Jf,) mm.
      count: H (static).

    Returns:
      points (Jf, H, 3, B) mm (padding slots hold the anchor) and valid (Jf, H, B) bool.
    """
    d2 = jnp.sum(
        jnp.square(pool.points[:, :, :, None] - anchors_xyz[:, None, :, :]), axis=2
    )  # (Jf, M, B)
    inside = pool.keep[:, :, None] & (d2 <= jnp.square(radius)[:, None, None])
    key = jnp.where(inside, pool.score[:, :, None], -jnp.inf)
    M = key.shape[1]
    if count > M:
        key = jnp.concatenate(
            [key, jnp.full((key.shape[0], count - M, key.shape[2]), -jnp.inf, key.dtype)], 1
        )
    vals, idx = jax.lax.top_k(jnp.moveaxis(key, 1, -1), count)  # (Jf, B, H)
    valid = jnp.moveaxis(jnp.isfinite(vals), -1, 1)  # (Jf, H, B)
    idx = jnp.moveaxis(jnp.minimum(idx, M - 1), -1, 1)  # (Jf, H, B)
    pts = jnp.take_along_axis(pool.points[:, :, None, :], idx[..., None], axis=1)  # (Jf,H,B,3)
    pts = jnp.moveaxis(pts, -1, 2)  # (Jf, H, 3, B)
    pts = jnp.where(valid[:, :, None, :], pts, anchors_xyz[:, None])
    return pts, valid
