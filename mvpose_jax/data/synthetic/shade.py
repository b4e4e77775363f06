"""Surface attributes and shading of a ray-cast G-buffer (JAX, jitted)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.data.synthetic.primitives import BOX, Scene, pad_primitives
from mvpose_jax.data.synthetic.render import GBuffer, _camera_local_maps
from mvpose_jax.geometry import Rig

#: the most point lights a scene may have.
MAX_LIGHTS = 8
_ROOM_NORMALS = np.array(
    [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], np.float32
)


@dataclasses.dataclass
class Lighting:
    """Ambient level and point lights (room frame).

    The shaded colour is ambient light plus a few lights, each treated as a directional
    (Lambertian) light arriving from its position toward ``focus`` (the table), with
    intensity ``2 I / (1 + (r / falloff_mm)**2)`` for its distance r to that point.
    Directional lights keep shading cheap per pixel; there are no shadows (an operating
    room's ceiling lights are many and diffuse).

    Attributes:
      ambient: scalar in [0, 1].
      positions: (K, 3) light positions, mm.
      intensities: (K,) light intensities.
      falloff_mm: distance scale of the intensity falloff, mm.
      focus: (3,) room point the lights are aimed at, mm.
    """

    ambient: float
    positions: np.ndarray
    intensities: np.ndarray
    falloff_mm: float = 3000.0
    focus: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass
class Surface:
    """Per-pixel surface attributes of V views.

    Attributes:
      color: (V, H, W, 3) float32 linear RGB in [0, 1] (noise-free), 0 where nothing is hit.
      normal: (V, H, W, 3) float32 unit normals in the camera frame (facing the camera).
      cos_view: (V, H, W) float32 cosine between the normal and the direction to the camera.
      albedo_luma: (V, H, W) float32 luminance of the (textured) albedo.
      ir_dropout: (V, H, W) float32 probability of a missing depth reading of the material.
      instance: (V, H, W) int32 instance (0 scenery, k >= 1 person k, -1 nothing hit).
      part: (V, H, W) int32 part code (-1 nothing hit; room faces use the codes given to
        :func:`shade`).
    """

    color: jax.Array
    normal: jax.Array
    cos_view: jax.Array
    albedo_luma: jax.Array
    ir_dropout: jax.Array
    instance: jax.Array
    part: jax.Array


def _wave(x):
    """A smooth periodic wave in [-1, 1] with period 1 (a parabolic stand-in for a sine)."""
    f = x - jnp.floor(x)
    return 8.0 * f * (1.0 - f) - 1.0


def _texture(p, amp, period, seed):
    """Procedural texture factor around 1 at room points p = (x, y, z) arrays, mm.

    Fabric-like folds (two waves of incommensurate directions) plus a fine hash noise on a
    grid of ``period / 4``; ``seed`` (per primitive) shifts both. Built from floors,
    multiplies and an integer hash, which vectorise far better on CPU than sines.
    """
    sx, sy, sz = (c / period for c in p)
    wr = 0.5 * (
        _wave(0.27 * sx + 0.14 * sy - 0.1 * sz + 0.16 * seed)
        + _wave(0.37 * sy - 0.21 * sz + 0.06 * sx + 0.32 * seed)
    )
    cell = [jnp.floor(c * 4.0).astype(jnp.int32).astype(jnp.uint32) for c in (sx, sy, sz)]
    h = (
        (cell[0] * jnp.uint32(73856093))
        ^ (cell[1] * jnp.uint32(19349663))
        ^ (cell[2] * jnp.uint32(83492791))
        ^ (seed * 1000.0).astype(jnp.uint32)
    )
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    noise = (h >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)
    return 1.0 + amp * (0.7 * wr + 0.6 * (noise - 0.5))


def _pixel_points(depth, focal, principal):
    """Ray directions (dx, dy, 1) of every pixel and its camera-frame hit point (px, py, pz)."""
    nviews, height, width = depth.shape
    vv, uu = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    dx = (uu[None] - principal[:, 0, None, None]) / focal[:, 0, None, None]
    dy = (vv[None] - principal[:, 1, None, None]) / focal[:, 1, None, None]
    return dx, dy, (dx * depth, dy * depth, depth)


def _primitive_fields(pidx, cam_from_world, shapes, materials, *, exact_normals):
    """Per-pixel fields of the primitive hit, one (V, H, W) array each: with exact normals
    the canonical map M (9) and o (3), L and kind first; always albedo (3), texture (2), IR
    dropout, instance and part.

    Args:
      pidx: (V, H, W) index of the primitive hit (0 where none).
      cam_from_world: (V, 4, 4).
      shapes: the primitives' (kind, center, rotation, scale, half_length).
      materials: their (albedo, texture, ir_dropout, instance, part).
    """
    kind, center, rotation, scale, half_length = shapes
    albedo, texture, ir_dropout, instance, part = materials
    nviews = pidx.shape[0]
    nprim = kind.shape[0]
    per_prim = [
        albedo,
        texture,
        ir_dropout[:, None],
        instance[:, None].astype(jnp.float32),
        part[:, None].astype(jnp.float32),
    ]
    if exact_normals:
        per_prim = [half_length[:, None], kind[:, None].astype(jnp.float32)] + per_prim
    per_prim = jnp.broadcast_to(
        jnp.concatenate(per_prim, axis=1)[None], (nviews, nprim, sum(x.shape[1] for x in per_prim))
    )
    if exact_normals:
        m, o = _camera_local_maps(cam_from_world, center, rotation, scale)
        table = jnp.concatenate([m.reshape(nviews, nprim, 9), o, per_prim], axis=2)
    else:
        table = per_prim
    # Gather every field separately from a small (V * P,) table: per-pixel arrays stay
    # contiguous (structure of arrays), which XLA vectorises far better than rows.
    flat = jnp.arange(nviews, dtype=jnp.int32)[:, None, None] * nprim + pidx
    fields = jnp.moveaxis(table, -1, 0).reshape(table.shape[-1], nviews * nprim)
    return jax.lax.optimization_barrier([fields[k][flat] for k in range(table.shape[-1])])


def _analytic_normals(row, p):
    """Camera-frame normals (unnormalised) of the primitives hit at points ``p``, from the
    first 14 fields of :func:`_primitive_fields`; returns (normal, the remaining fields)."""
    px, py, pz = p
    mm = row[:9]
    q = [mm[3 * i] * px + mm[3 * i + 1] * py + mm[3 * i + 2] * pz + row[9 + i] for i in range(3)]
    hl = row[12]
    is_box = row[13] == BOX
    # Canonical gradients: capsule = q minus its closest axis point; box = face normal.
    aq = [jnp.abs(c) for c in q]
    bx = (aq[0] >= aq[1]) & (aq[0] >= aq[2])
    by = ~bx & (aq[1] >= aq[2])
    bz = ~bx & ~by
    gb = [jnp.where(b, jnp.sign(c), 0.0) for b, c in zip((bx, by, bz), q)]
    gc = [q[0], q[1], q[2] - jnp.clip(q[2], -hl, hl)]
    g = [jnp.where(is_box, b, c) for b, c in zip(gb, gc)]
    return [mm[i] * g[0] + mm[3 + i] * g[1] + mm[6 + i] * g[2] for i in range(3)], row[14:]


def _depth_normals(p):
    """Normals (unnormalised) from the depth image: the cross product of central differences
    of the back-projected points ``p`` (wrong only across depth discontinuities)."""

    def diff(c, axis):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        cp = jnp.pad(c, pad, mode="edge")
        hi = jax.lax.slice_in_dim(cp, 2, cp.shape[axis], axis=axis)
        lo = jax.lax.slice_in_dim(cp, 0, cp.shape[axis] - 2, axis=axis)
        return hi - lo

    du = [diff(c, 2) for c in p]
    dv = [diff(c, 1) for c in p]
    return [
        du[1] * dv[2] - du[2] * dv[1],
        du[2] * dv[0] - du[0] * dv[2],
        du[0] * dv[1] - du[1] * dv[0],
    ]


def _facing_normals(n_prim, face, on_prim, rot, dx, dy, *, exact_normals):
    """Unit camera-frame normals facing the camera and the cosine to the viewing ray."""
    # Room faces are axis-aligned: the camera-frame normal of face f is a column of R.
    rn = jnp.asarray(_ROOM_NORMALS)
    n_room_w = [rn[:, j][face] for j in range(3)]
    n_room = [sum(rot[:, i, j, None, None] * n_room_w[j] for j in range(3)) for i in range(3)]
    if not exact_normals:
        n_room = n_prim
    n = [jnp.where(on_prim, a, b) for a, b in zip(n_prim, n_room)]
    inv = jax.lax.rsqrt(jnp.maximum(n[0] ** 2 + n[1] ** 2 + n[2] ** 2, 1e-24))
    n = [c * inv for c in n]
    dinv = jax.lax.rsqrt(dx * dx + dy * dy + 1.0)
    cos_view = -(n[0] * dx + n[1] * dy + n[2]) * dinv
    flip = jnp.where(cos_view < 0, -1.0, 1.0)
    n = [c * flip for c in n]
    cos_view = jnp.abs(cos_view)
    # Barriers make XLA materialise values used by several outputs once, instead of
    # fusing (and recomputing) their whole producer chain into every consumer.
    return jax.lax.optimization_barrier((n, cos_view))


def _room_points(rot, cam_from_world, p_cam):
    """Room-frame hit points (x, y, z arrays, mm) of camera-frame points ``p_cam``."""
    rt = jnp.swapaxes(rot, -1, -2)
    eye = -jnp.einsum("vij,vj->vi", rt, cam_from_world[:, :3, 3])
    pw = [
        sum(rt[:, i, j, None, None] * p_cam[j] for j in range(3)) + eye[:, i, None, None]
        for i in range(3)
    ]
    return jax.lax.optimization_barrier(pw)


def _textured_albedo(row, on_prim, face, pidx, pw, room_albedo, room_texture):
    """The (r, g, b) albedo at every hit point, with the procedural texture applied."""
    ralb = jnp.moveaxis(room_albedo, -1, 0)
    rtex = jnp.moveaxis(room_texture, -1, 0)
    alb = [jnp.where(on_prim, row[c], ralb[c][face]) for c in range(3)]
    tex = [jnp.where(on_prim, row[3 + c], rtex[c][face]) for c in range(2)]
    seed = jnp.where(on_prim, pidx.astype(jnp.float32) * 0.37, face.astype(jnp.float32) * 1.3)
    factor = _texture(pw, tex[0], jnp.maximum(tex[1], 1.0), seed)
    return jax.lax.optimization_barrier([jnp.clip(a * factor, 0.0, 1.0) for a in alb])


def _surface(
    depth,
    prim,
    face,
    cam_from_world,
    focal,
    principal,
    kind,
    center,
    rotation,
    scale,
    half_length,
    albedo,
    texture,
    ir_dropout,
    instance,
    part,
    room_albedo,
    room_texture,
    room_part,
    light_dir,
    light_int,
    ambient,
    *,
    exact_normals=True,
):
    """The fields of :class:`Surface` (normals as three arrays) of a G-buffer, traced inside
    the jitted stages; arguments: the G-buffer then :func:`shade_inputs`."""
    hit = depth > 0
    on_prim = prim >= 0
    pidx = jnp.maximum(prim, 0)
    dx, dy, p_cam = _pixel_points(depth, focal, principal)
    row = _primitive_fields(
        pidx,
        cam_from_world,
        (kind, center, rotation, scale, half_length),
        (albedo, texture, ir_dropout, instance, part),
        exact_normals=exact_normals,
    )
    if exact_normals:
        n_prim, row = _analytic_normals(row, p_cam)
    else:
        n_prim = _depth_normals(p_cam)
    rot = cam_from_world[:, :3, :3]
    n, cos_view = _facing_normals(n_prim, face, on_prim, rot, dx, dy, exact_normals=exact_normals)
    pw = _room_points(rot, cam_from_world, p_cam)
    alb = _textured_albedo(row, on_prim, face, pidx, pw, room_albedo, room_texture)
    lum = ambient
    for k in range(light_dir.shape[1]):
        lam = (
            n[0] * light_dir[:, k, 0, None, None]
            + n[1] * light_dir[:, k, 1, None, None]
            + n[2] * light_dir[:, k, 2, None, None]
        )
        lum = lum + light_int[k] * jnp.maximum(lam, 0.0)
    color = jnp.stack([jnp.where(hit, a * lum, 0.0) for a in alb], -1)
    luma = alb[0] * 0.299 + alb[1] * 0.587 + alb[2] * 0.114
    irp = jnp.where(on_prim, row[5], 0.0)
    inst = jnp.where(hit, jnp.where(on_prim, row[6].astype(jnp.int32), 0), -1)
    prt = jnp.where(hit, jnp.where(on_prim, row[7].astype(jnp.int32), room_part[face]), -1)
    return color, n, jnp.where(hit, cos_view, 0.0), luma, irp, inst, prt


@jax.jit
def _shade(*args):
    color, n, cos_view, luma, irp, inst, prt = _surface(*args)
    return color, jnp.stack(n, -1), cos_view, luma, irp, inst, prt


def shade(
    gbuf: GBuffer, scene: Scene, rig: Rig, lighting: Lighting, room_parts=(0, 0, 0, 0, 0, 0)
) -> Surface:
    """Computes normals, albedo, shading and id maps of a G-buffer.

    Args:
      gbuf: the output of :func:`render.cast` for ``scene`` and ``rig``.
      scene: the scene that was cast.
      rig: its cameras.
      lighting: ambient and point lights.
      room_parts: 6 part codes of the room faces (order :data:`render.ROOM_FACES`).

    Returns:
      A :class:`Surface`.
    """
    return Surface(
        *_shade(
            gbuf.depth, gbuf.prim, gbuf.room_face, *shade_inputs(scene, rig, lighting, room_parts)
        )
    )


def shade_inputs(scene: Scene, rig: Rig, lighting: Lighting, room_parts=(0, 0, 0, 0, 0, 0)):
    """Device inputs of the shader after the G-buffer (cameras, primitives, room, lights)."""
    prims = pad_primitives(scene.primitives)
    room = scene.room
    r_alb = np.full((6, 3), 0.5) if room is None else np.asarray(room.albedo)
    r_tex = np.zeros((6, 2)) if room is None else np.asarray(room.texture)
    pos = np.asarray(lighting.positions, np.float64).reshape(-1, 3)
    inten = np.asarray(lighting.intensities, np.float64).reshape(-1)
    if pos.shape[0] != inten.shape[0] or not 1 <= pos.shape[0] <= MAX_LIGHTS:
        raise ValueError(
            f"shade: need 1 to {MAX_LIGHTS} light positions and intensities, got "
            f"{pos.shape} and {inten.shape}"
        )
    # Directional equivalents, in every camera's frame, padded to MAX_LIGHTS dark lights
    # so the jitted shader compiles once.
    to_light = pos - np.asarray(lighting.focus, np.float64)
    dist = np.linalg.norm(to_light, axis=1)
    dirs = np.where(dist[:, None] > 1.0, to_light / np.maximum(dist, 1.0)[:, None], [0, 0, 1.0])
    eff = 2.0 * inten / (1.0 + (dist / float(lighting.falloff_mm)) ** 2)
    pad = MAX_LIGHTS - pos.shape[0]
    dirs = np.concatenate([dirs, np.tile([[0.0, 0.0, 1.0]], (pad, 1))])
    eff = np.concatenate([eff, np.zeros(pad)])
    rot = np.asarray(rig.cameras.cam_from_world, np.float64)[:, :3, :3]
    dirs_cam = np.einsum("vij,kj->vki", rot, dirs)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return (
        rig.cameras.cam_from_world,
        rig.cameras.focal,
        rig.cameras.principal,
        jnp.asarray(prims.kind, jnp.int32),
        f32(prims.center),
        f32(prims.rotation),
        f32(prims.scale),
        f32(prims.half_length),
        f32(prims.albedo),
        f32(prims.texture),
        f32(prims.ir_dropout),
        jnp.asarray(prims.instance, jnp.int32),
        jnp.asarray(prims.part, jnp.int32),
        f32(r_alb),
        f32(r_tex),
        jnp.asarray(room_parts, jnp.int32),
        f32(dirs_cam),
        f32(eff),
        f32(lighting.ambient),
    )
