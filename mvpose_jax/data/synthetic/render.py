"""A jit-compiled JAX ray caster for scenes of capsules, ellipsoids and boxes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.data.synthetic.primitives import (
    BOX,
    CAPSULE,
    ID_BITS,
    Primitives,
    Room,
    Scene,
    pad_primitives,
)
from mvpose_jax.geometry import Rig

__all__ = ["GBuffer", "build_pairs", "cast", "cast_inputs", "check_rig_for_room"]

#: depth quantum of packed keys: 1/Z_SCALE mm.
_Z_SCALE = 16.0
#: the farthest depth a key can hold, mm.
_MAX_DEPTH_MM = float((2**31 - 1) // 2**ID_BITS) / _Z_SCALE - 1.0
_NO_HIT = np.int32(2**31 - 1)
_NEAR_MM = 10.0


# --------------------------------------------------------------------------------------
# host side: culling into (tile, primitive) pairs


def _bucket(n: int, minimum: int = 256) -> int:
    """Padded size for ``n`` pairs: powers of two times 1 or 1.5, at least ``minimum``."""
    size = minimum
    while size < n:
        size = size * 3 // 2 if (size & (size - 1)) == 0 else size * 4 // 3
    return size


def check_rig_for_room(rig: Rig, room: Room | None) -> None:
    """Raises ValueError when a camera is not finite or lies outside the room."""
    centres = np.asarray(rig.cameras.center, np.float64)
    if not np.all(np.isfinite(np.asarray(rig.cameras.cam_from_world))):
        raise ValueError("rig: a camera transform has non-finite entries")
    if not np.all(np.isfinite(np.asarray(rig.cameras.focal))) or not np.all(
        np.isfinite(np.asarray(rig.cameras.principal))
    ):
        raise ValueError("rig: camera intrinsics have non-finite entries")
    if room is None:
        return
    for v, c in enumerate(centres):
        if c[2] <= room.lo[2] + 1.0:
            raise ValueError(
                f"rig: camera {v + 1} is below the floor (z = {c[2]:.0f} mm, "
                f"floor at {room.lo[2]:.0f} mm)"
            )
        if np.any(c <= room.lo) or np.any(c >= room.hi):
            raise ValueError(
                f"rig: camera {v + 1} at {np.round(c).tolist()} mm is outside the "
                f"room [{np.round(room.lo).tolist()}, {np.round(room.hi).tolist()}]"
            )


def build_pairs(prims: Primitives, rig: Rig, tile: int) -> np.ndarray:
    """Lists the (view, tile, primitive) triples whose bounding boxes overlap.

    Args:
      prims: P primitives (room frame).
      rig: V cameras.
      tile: tile side in pixels.

    Returns:
      (N, 3) int32 rows (view, tile index within the view = ty * ntx + tx, primitive index).
    """
    h, w = rig.image_size
    ntx = -(-w // tile)
    cfw = np.asarray(rig.cameras.cam_from_world, np.float64)
    focal = np.asarray(rig.cameras.focal, np.float64)
    principal = np.asarray(rig.cameras.principal, np.float64)
    rows = []
    if len(prims) == 0:
        return np.zeros((0, 3), np.int32)
    signs = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64
    )
    for v in range(cfw.shape[0]):
        rot = cfw[v, :3, :3]
        c_cam = prims.center @ rot.T + cfw[v, :3, 3]
        r_cam = np.einsum("ij,pjk->pik", rot, prims.rotation)
        local_ext = prims.scale.copy()
        is_caps = prims.kind == CAPSULE
        local_ext[is_caps, 2] *= 1.0 + prims.half_length[is_caps]
        # Extent of the local box (half-extents local_ext) along each camera axis.
        ext = np.einsum("pij,pj->pi", np.abs(r_cam), local_ext)
        corners = c_cam[:, None, :] + signs[None] * ext[:, None, :]
        z = corners[..., 2]
        behind = z.max(axis=1) < _NEAR_MM
        straddle = (z.min(axis=1) < _NEAR_MM) & ~behind
        safe_z = np.maximum(z, _NEAR_MM)
        u = focal[v, 0] * corners[..., 0] / safe_z + principal[v, 0]
        vv = focal[v, 1] * corners[..., 1] / safe_z + principal[v, 1]
        umin, umax = u.min(1), u.max(1)
        vmin, vmax = vv.min(1), vv.max(1)
        umin = np.where(straddle, 0.0, umin)
        umax = np.where(straddle, w - 1.0, umax)
        vmin = np.where(straddle, 0.0, vmin)
        vmax = np.where(straddle, h - 1.0, vmax)
        keep = ~behind & (umax >= 0) & (umin <= w - 1) & (vmax >= 0) & (vmin <= h - 1)
        tx0 = np.clip(np.ceil(umin), 0, w - 1).astype(np.int64) // tile
        tx1 = np.clip(np.floor(umax), 0, w - 1).astype(np.int64) // tile
        ty0 = np.clip(np.ceil(vmin), 0, h - 1).astype(np.int64) // tile
        ty1 = np.clip(np.floor(vmax), 0, h - 1).astype(np.int64) // tile
        keep &= (tx1 >= tx0) & (ty1 >= ty0)
        idx = np.nonzero(keep)[0]
        if idx.size == 0:
            continue
        nx = tx1[idx] - tx0[idx] + 1
        ny = ty1[idx] - ty0[idx] + 1
        counts = nx * ny
        prim_rep = np.repeat(idx, counts)
        start = np.repeat(np.cumsum(counts) - counts, counts)
        local = np.arange(prim_rep.size) - start
        nx_rep = np.repeat(nx, counts)
        tx = np.repeat(tx0[idx], counts) + local % nx_rep
        ty = np.repeat(ty0[idx], counts) + local // nx_rep
        rows.append(np.stack([np.full_like(tx, v), ty * ntx + tx, prim_rep], axis=1))
    if not rows:
        return np.zeros((0, 3), np.int32)
    return np.concatenate(rows).astype(np.int32)


# --------------------------------------------------------------------------------------
# device side


def _canonical_hits(ox, oy, oz, dx, dy, dz, kind, half_length):
    """Nearest entering hit parameter t of canonical shapes, +inf when missed.

    Components are passed separately (structure of arrays), which lets XLA vectorise the
    arithmetic over rays. All arguments broadcast against each other.

    Args:
      ox, oy, oz: canonical ray origins; dx, dy, dz: canonical directions.
      kind: :data:`CAPSULE` or :data:`BOX`; half_length: capsule half-length.
    """
    inf = jnp.float32(jnp.inf)
    dd = dx * dx + dy * dy + dz * dz
    inv_dd = 1.0 / dd
    bxy = ox * dx + oy * dy
    cxy = ox * ox + oy * oy

    def sphere(z0):
        b = bxy + z0 * dz
        c = cxy + z0 * z0 - 1.0
        disc = b * b - dd * c
        t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_dd
        return jnp.where((disc >= 0) & (t > 0), t, inf)

    # Infinite cylinder x^2 + y^2 = 1 restricted to |z| <= L; the capsule is the union of
    # that piece and the two end spheres, so its entry is the nearest of their entries.
    a2 = dx * dx + dy * dy
    disc2 = bxy * bxy - a2 * (cxy - 1.0)
    tc = (-bxy - jnp.sqrt(jnp.maximum(disc2, 0.0))) / jnp.maximum(a2, 1e-12)
    zc = oz + tc * dz
    tc = jnp.where(
        (disc2 >= 0) & (a2 > 1e-12) & (tc > 0) & (jnp.abs(zc) <= half_length) & (half_length > 0),
        tc,
        inf,
    )
    t_caps = jnp.minimum(tc, jnp.minimum(sphere(oz - half_length), sphere(oz + half_length)))

    def slab(o, d):
        inv = 1.0 / jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
        t1 = (-1.0 - o) * inv
        t2 = (1.0 - o) * inv
        return jnp.minimum(t1, t2), jnp.maximum(t1, t2)

    n0, f0 = slab(ox, dx)
    n1, f1 = slab(oy, dy)
    n2, f2 = slab(oz, dz)
    tnear = jnp.maximum(jnp.maximum(n0, n1), n2)
    tfar = jnp.minimum(jnp.minimum(f0, f1), f2)
    t_box = jnp.where((tnear <= tfar) & (tnear > 0), tnear, inf)
    return jnp.where(kind == BOX, t_box, t_caps)


def _camera_local_maps(cam_from_world, center, rotation, scale):
    """Per view and primitive: M = diag(1/s) R_cam^T (3, 3) and canonical origin (3,)."""
    rot_c = jnp.einsum("vij,pjk->vpik", cam_from_world[:, :3, :3], rotation)
    c_cam = (
        jnp.einsum("vij,pj->vpi", cam_from_world[:, :3, :3], center)
        + cam_from_world[:, None, :3, 3]
    )
    m = jnp.swapaxes(rot_c, -1, -2) / scale[None, :, :, None]
    o = -jnp.einsum("vpij,vpj->vpi", m, c_cam)
    return m, o


def _room_hits(cam_from_world, focal, principal, lo, hi, u, v):
    """Exit depth (camera z) and face of rays through pixels (u, v) leaving a box from inside.

    Args:
      u, v: (H, W) pixel coordinates.

    Returns:
      z (V, H, W) float32 and face (V, H, W) int32 (order :data:`ROOM_FACES`).
    """
    rt = jnp.swapaxes(cam_from_world[:, :3, :3], -1, -2)  # world_from_cam rotation
    eye = -jnp.einsum("vij,vj->vi", rt, cam_from_world[:, :3, 3])
    dx = (u[None] - principal[:, 0, None, None]) / focal[:, 0, None, None]
    dy = (v[None] - principal[:, 1, None, None]) / focal[:, 1, None, None]
    ts = []
    for k in range(3):
        dk = rt[:, k, 0, None, None] * dx + rt[:, k, 1, None, None] * dy + rt[:, k, 2, None, None]
        ek = eye[:, k, None, None]
        safe = jnp.where(jnp.abs(dk) > 1e-12, dk, 1e-12)
        tk = jnp.where(dk > 0, (hi[k] - ek) / safe, (lo[k] - ek) / safe)
        ts.append((jnp.where(jnp.abs(dk) > 1e-12, tk, jnp.inf), dk > 0))
    (tx, px), (ty, py), (tz, pz) = ts
    face_x = jnp.where(px, 3, 2)
    face_y = jnp.where(py, 5, 4)
    face_z = jnp.where(pz, 1, 0)
    t = jnp.minimum(jnp.minimum(tx, ty), tz)
    face = jnp.where(tz <= jnp.minimum(tx, ty), face_z, jnp.where(tx <= ty, face_x, face_y))
    return t, face.astype(jnp.int32)


def _cast_impl(
    cam_from_world,
    focal,
    principal,
    kind,
    center,
    rotation,
    scale,
    half_length,
    pair_view,
    pair_tile,
    pair_prim,
    room_lo,
    room_hi,
    *,
    height,
    width,
    tile,
    has_room,
):
    """Nearest-hit G-buffer. Returns depth (V,H,W) f32 mm (0 = none), ids (V,H,W) int32
    (-1 none, 0 room, k = primitive k-1), room face (V,H,W) int32."""
    nviews = cam_from_world.shape[0]
    ntx, nty = -(-width // tile), -(-height // tile)
    m, o = _camera_local_maps(cam_from_world, center, rotation, scale)
    pm = m[pair_view, pair_prim]  # (N, 3, 3)
    po = o[pair_view, pair_prim]  # (N, 3)
    fx, fy = focal[pair_view, 0], focal[pair_view, 1]
    cx, cy = principal[pair_view, 0], principal[pair_view, 1]
    tx = (pair_tile % ntx).astype(jnp.float32)
    ty = (pair_tile // ntx).astype(jnp.float32)
    # d_q = M d with d = (dx0 + j/fx, dy0 + i/fy, 1): a base vector plus two steps.
    dx0 = (tx * tile - cx) / fx
    dy0 = (ty * tile - cy) / fy
    jj = jnp.tile(jnp.arange(tile, dtype=jnp.float32), tile)[None]
    ii = jnp.repeat(jnp.arange(tile, dtype=jnp.float32), tile)[None]
    dq = []
    for k in range(3):
        base = pm[:, k, 0] * dx0 + pm[:, k, 1] * dy0 + pm[:, k, 2]
        dq.append(
            base[:, None] + jj * (pm[:, k, 0] / fx)[:, None] + ii * (pm[:, k, 1] / fy)[:, None]
        )
    pk = kind[pair_prim][:, None]
    pl = half_length[pair_prim][:, None]
    t = _canonical_hits(po[:, 0, None], po[:, 1, None], po[:, 2, None], *dq, pk, pl)
    zq = jnp.round(jnp.clip(t, 0.0, _MAX_DEPTH_MM) * _Z_SCALE).astype(jnp.int32)
    keys = jnp.where(jnp.isfinite(t), zq * (2**ID_BITS) + (pair_prim[:, None] + 1), _NO_HIT)
    flat_tile = pair_view * (ntx * nty) + pair_tile
    buf = jnp.full((nviews * ntx * nty + 1, tile * tile), _NO_HIT, jnp.int32)
    buf = buf.at[flat_tile].min(keys, mode="drop")
    img = buf[:-1].reshape(nviews, nty, ntx, tile, tile).transpose(0, 1, 3, 2, 4)
    img = img.reshape(nviews, nty * tile, ntx * tile)[:, :height, :width]
    vv, uu = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    if has_room:
        tr, face = _room_hits(cam_from_world, focal, principal, room_lo, room_hi, uu, vv)
        zr = jnp.round(jnp.clip(tr, 0.0, _MAX_DEPTH_MM) * _Z_SCALE).astype(jnp.int32)
        room_key = jnp.where(jnp.isfinite(tr) & (tr > 0), zr * (2**ID_BITS), _NO_HIT)
        img = jnp.minimum(img, room_key)
    else:
        face = jnp.zeros(img.shape, jnp.int32)
    hit = img != _NO_HIT
    depth = jnp.where(hit, (img >> ID_BITS).astype(jnp.float32) / _Z_SCALE, 0.0)
    ids = jnp.where(hit, img & (2**ID_BITS - 1), -1)
    return depth, ids, face


_cast = jax.jit(_cast_impl, static_argnames=("height", "width", "tile", "has_room"))


@dataclasses.dataclass
class GBuffer:
    """Noise-free per-pixel render of V views.

    Attributes:
      depth: (V, H, W) float32 camera-frame z, mm; 0 where a ray hits nothing.
      prim: (V, H, W) int32 primitive index hit, -1 for the room shell or nothing.
      room_face: (V, H, W) int32 face of the room shell (meaningful where ``prim == -1`` and
        ``depth > 0``).
    """

    depth: jax.Array
    prim: jax.Array
    room_face: jax.Array


def cast(scene: Scene, rig: Rig, *, tile: int = 16) -> GBuffer:
    """Ray-casts ``scene`` from every camera of ``rig`` (exact nearest hit per pixel).

    Rays leave the optical centre through pixel centres (pinhole, distortion ignored as in
    MVOR's own projection code) with camera-frame direction ``((u - cx) / fx, (v - cy) / fy,
    1)``, so a hit's ray parameter is its camera depth ``z``; an affine map keeps ray
    parameters, so each hit is found in the primitive's canonical frame. The host lists the
    (view, tile, primitive) triples whose projected bounding boxes overlap
    (:func:`build_pairs`, a conservative bound, so occlusion is exact); the device keeps the
    nearest hit per pixel with one scatter-min over packed keys ``zq * 2**ID_BITS + id``
    (``zq`` = depth in 1/:data:`_Z_SCALE` mm). The room shell, if any, is evaluated densely
    for every pixel and takes id 0.

    Args:
      scene: the primitives (and optional room shell), room frame, mm.
      rig: V cameras of one image size.
      tile: tile side used for culling (a speed knob; results do not depend on it).

    Returns:
      A :class:`GBuffer`.
    """
    args, static = cast_inputs(scene, rig, tile)
    depth, ids, face = _cast(*args, **static)
    return GBuffer(depth=depth, prim=jnp.where(ids > 0, ids - 1, -1), room_face=face)


def cast_inputs(scene: Scene, rig: Rig, tile: int):
    """Validated, padded device inputs of the ray caster: (positional args, static kwargs)."""
    scene.validate()
    check_rig_for_room(rig, scene.room)
    if tile <= 0:
        raise ValueError(f"cast: tile must be positive, got {tile}")
    prims = scene.primitives
    h, w = rig.image_size
    pairs = build_pairs(prims, rig, tile)
    n = _bucket(pairs.shape[0])
    ntx, nty = -(-w // tile), -(-h // tile)
    pad = n - pairs.shape[0]
    # Padded pairs point at the dropped overflow tile.
    view = np.concatenate([pairs[:, 0], np.full(pad, rig.num_views - 1)]).astype(np.int32)
    tile_idx = np.concatenate([pairs[:, 1], np.full(pad, ntx * nty)]).astype(np.int32)
    prim = np.concatenate([pairs[:, 2], np.zeros(pad)]).astype(np.int32)
    padded = pad_primitives(prims)
    room = scene.room
    lo = np.zeros(3) if room is None else np.asarray(room.lo)
    hi = np.ones(3) if room is None else np.asarray(room.hi)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    args = (
        rig.cameras.cam_from_world,
        rig.cameras.focal,
        rig.cameras.principal,
        jnp.asarray(padded.kind, jnp.int32),
        f32(padded.center),
        f32(padded.rotation),
        f32(padded.scale),
        f32(padded.half_length),
        jnp.asarray(view),
        jnp.asarray(tile_idx),
        jnp.asarray(prim),
        f32(lo),
        f32(hi),
    )
    return args, dict(height=h, width=w, tile=tile, has_room=room is not None)
