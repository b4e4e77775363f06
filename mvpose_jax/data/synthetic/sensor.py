"""A Kinect-like RGB-D sensor model applied to noise-free renders (JAX, jitted)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mvpose_jax.data.synthetic.shade import Surface

_DEPTH_FLAGS = (
    "noise",
    "quantize",
    "edge_holes",
    "shadow_holes",
    "grazing_holes",
    "dark_holes",
    "range_limit",
)
_COLOR_FLAGS = ("exposure", "blur", "noise")


def _hash_bits(seed, shape, stream: int):
    """Counter-based random uint32 words: a murmur3 finaliser of (element index, seed, stream).

    Much cheaper on CPU than ``jax.random`` for image-sized noise; the per-frame ``seed``
    is drawn from the frame's ``jax.random`` key.
    """
    n = 1
    for d in shape:
        n *= d
    x = jnp.arange(n, dtype=jnp.uint32).reshape(shape)
    x = (
        x * jnp.uint32(0x9E3779B1)
        + seed * jnp.uint32(0x85EBCA77)
        + jnp.uint32((stream * 0xC2B2AE3D) & 0xFFFFFFFF)
    )
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def _hash_uniform(seed, shape, stream: int):
    """Uniform numbers in [0, 1) from :func:`_hash_bits` (24 bits of resolution)."""
    return (_hash_bits(seed, shape, stream) >> 8).astype(jnp.float32) * jnp.float32(2.0**-24)


def _hash_normal(seed, shape, stream: int):
    """Standard normal numbers by Box-Muller on two :func:`_hash_uniform` streams."""
    u1 = 1.0 - _hash_uniform(seed, shape, 2 * stream)
    u2 = _hash_uniform(seed, shape, 2 * stream + 1)
    return jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos(2.0 * jnp.pi * u2)


def _triangular_rgb(seed, shape, stream: int):
    """Zero-mean unit-variance noise (V, H, W, 3) for shape (V, H, W): per channel the sum
    of two 10-bit uniforms (a triangular distribution), taken from the bit fields of two
    hash words per pixel."""
    a = _hash_bits(seed, shape, 2 * stream)
    b = _hash_bits(seed, shape, 2 * stream + 1)
    scale = jnp.float32(1.0 / 1024.0)
    chans = [
        (((a >> (10 * c)) & 1023) + ((b >> (10 * c)) & 1023)).astype(jnp.float32) * scale
        for c in range(3)
    ]
    return (jnp.stack(chans, -1) - 1.0 + scale) * jnp.float32(np.sqrt(6.0))


def gamma_encode(x):
    """Display encoding ``x ** (1 / 2.2)`` approximated as ``1.138 sqrt(x) - 0.138 x``
    (within 0.011 of the power law above x = 0.03; a square root is far cheaper than a
    power on CPU)."""
    x = jnp.clip(x, 0.0, 1.0)
    return jnp.clip(1.138 * jnp.sqrt(x) - 0.138 * x, 0.0, 1.0)


def _blur(img, sigma):
    """Separable Gaussian blur of (V, H, W, C) with edge padding; radius 2 sigma."""
    radius = max(1, int(round(2.0 * sigma)))
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    pad = jnp.pad(img, ((0, 0), (radius, radius), (0, 0), (0, 0)), mode="edge")
    h = img.shape[1]
    img = sum(k[i] * pad[:, i : i + h] for i in range(2 * radius + 1))
    pad = jnp.pad(img, ((0, 0), (0, 0), (radius, radius), (0, 0)), mode="edge")
    w = img.shape[2]
    return sum(k[i] * pad[:, :, i : i + w] for i in range(2 * radius + 1))


def depth_model(key, depth, cos_view, luma, irp, focal_x, *, flags, params):
    p = dict(params)
    f = dict(flags)
    seed = jax.random.bits(key, (), jnp.uint32)
    z = depth
    valid = z > 0
    if f["edge_holes"]:
        zp = jnp.pad(z, ((0, 0), (1, 1), (1, 1)), mode="edge")
        h, w = z.shape[1:]
        jump = jnp.zeros_like(z)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            jump = jnp.maximum(jump, jnp.abs(zp[:, dy : dy + h, dx : dx + w] - z))
        edge = jump > p["edge_jump_mm"] + p["edge_jump_rel"] * z
        valid &= ~(edge & (_hash_uniform(seed, z.shape, 1) < p["edge_prob"]))
    if f["grazing_holes"]:
        cos_max = jnp.cos(jnp.deg2rad(p["grazing_deg"]))
        valid &= ~((cos_view < cos_max) & (_hash_uniform(seed, z.shape, 2) < p["grazing_prob"]))
    if f["dark_holes"]:
        prob = jnp.maximum(jnp.where(luma < p["dark_luma"], p["dark_prob"], 0.0), irp)
        valid &= ~(_hash_uniform(seed, z.shape, 3) < prob)
    if f["shadow_holes"]:
        # The IR projector sits ``baseline_mm`` to the right (+x) of the depth camera: a
        # surface is unlit where a nearer one up to shadow_max_px pixels to its right
        # covers it from the projector, i.e. f b (1 / z_near - 1 / z) >= the pixel offset.
        fb = focal_x[:, None, None] * p["baseline_mm"]
        inv = jnp.where(z > 0, 1.0 / jnp.maximum(z, 1.0), 0.0)
        shadow = jnp.zeros(z.shape, bool)
        smax = int(p["shadow_max_px"])
        padded = jnp.pad(inv, ((0, 0), (0, 0), (0, smax)))
        w = z.shape[2]
        for sft in range(1, smax + 1):
            near = padded[:, :, sft : sft + w]
            shadow |= fb * (near - inv) >= sft
        valid &= ~shadow
    if f["noise"]:
        z = z + p["noise_coeff"] * z * z * _hash_normal(seed, z.shape, 4)
    if f["quantize"]:
        fb = focal_x[:, None, None] * p["baseline_mm"]
        disp = fb / jnp.maximum(z, 1.0)
        disp = jnp.round(disp * p["subpixel"]) / p["subpixel"]
        z = fb / jnp.maximum(disp, 1e-6)
    if f["range_limit"]:
        valid &= (z >= p["min_range_mm"]) & (z <= p["max_range_mm"])
    z = jnp.where(valid, jnp.round(z), 0.0)
    return jnp.clip(z, 0, 65535).astype(jnp.uint16)


def color_model(key, color, *, flags, params):
    p = dict(params)
    f = dict(flags)
    k_exp, k_wb, k_noise = jax.random.split(key, 3)
    seed = jax.random.bits(k_noise, (), jnp.uint32)
    nviews = color.shape[0]
    if f["exposure"]:
        gain = jnp.exp(p["exposure_sigma"] * jax.random.normal(k_exp, (nviews, 1, 1, 1)))
        wb = 1.0 + p["white_balance_sigma"] * jax.random.normal(k_wb, (nviews, 1, 1, 3))
        color = color * gain * wb
    if f["blur"] and p["blur_sigma"] > 0:
        color = _blur(color, p["blur_sigma"])
    color = gamma_encode(color)
    if f["noise"]:
        color = color + p["noise_sigma"] * _triangular_rgb(seed, color.shape[:3], 7)
    return jnp.round(jnp.clip(color, 0.0, 1.0) * 255.0).astype(jnp.uint8)


_depth_model = jax.jit(depth_model, static_argnames=("flags", "params"))
_color_model = jax.jit(color_model, static_argnames=("flags", "params"))


def sensor_statics(cfg: ml_collections.ConfigDict) -> dict:
    """Hashable static arguments of :func:`depth_model` / :func:`color_model` from a config."""
    dflags, dparams = _split(cfg.depth, _DEPTH_FLAGS + ("enabled",))
    cflags, cparams = _split(cfg.color, _COLOR_FLAGS + ("enabled",))
    return dict(
        depth_enabled=bool(cfg.depth.enabled),
        color_enabled=bool(cfg.color.enabled),
        dflags=tuple(x for x in dflags if x[0] != "enabled"),
        dparams=dparams,
        cflags=tuple(x for x in cflags if x[0] != "enabled"),
        cparams=cparams,
    )


def sense(
    key,
    color,
    depth,
    cos_view,
    luma,
    irp,
    focal_x,
    *,
    depth_enabled,
    color_enabled,
    dflags,
    dparams,
    cflags,
    cparams,
):
    """Traceable sensor model (see :func:`apply_sensor`); ``color`` (V, H, W, 3) linear RGB."""
    k_d, k_c = jax.random.split(key)
    if depth_enabled:
        depth_out = depth_model(
            k_d, depth, cos_view, luma, irp, focal_x, flags=dflags, params=dparams
        )
    else:
        depth_out = jnp.clip(jnp.round(depth), 0, 65535).astype(jnp.uint16)
    if color_enabled:
        color_out = color_model(k_c, color, flags=cflags, params=cparams)
    else:
        color_out = jnp.round(gamma_encode(color) * 255).astype(jnp.uint8)
    return color_out, depth_out


def _split(cfg: ml_collections.ConfigDict, names):
    flags = tuple((n, bool(cfg[n])) for n in names)
    params = tuple(
        sorted((k, float(v)) for k, v in cfg.items() if k not in names and not isinstance(v, bool))
    )
    return flags, params


def apply_sensor(
    key: jax.Array,
    surface: Surface,
    depth: jax.Array,
    focal_x: jax.Array,
    cfg: ml_collections.ConfigDict,
):
    """Turns a noise-free render into sensor images.

    Depth (structured-light sensor, after Khoshelham & Elberink 2012):

    * axial noise: Gaussian with standard deviation ``noise_coeff * z**2`` (z in mm; the
      default 1.5e-6 gives about 13 mm at 3 m);
    * disparity quantisation: depth is converted to disparity ``d = f * b / z`` (focal f px,
      baseline b mm), rounded to ``1 / subpixel`` pixel, and converted back, which makes steps
      of about ``z**2 / (f * b * subpixel)`` (about 26 mm at 3 m);
    * missing readings (0): at silhouette edges (a jump of more than ``edge_jump_mm`` plus
      ``edge_jump_rel * z`` to a 4-neighbour, dropped with probability ``edge_prob``), in the
      projector's shadow (a band left of every foreground edge, as wide as the disparity
      jump, up to ``shadow_max_px``), on grazing surfaces (angle to the viewing ray above
      ``grazing_deg``), on dark or IR-absorbing materials (albedo luminance below
      ``dark_luma``, or the material's own dropout probability), and outside
      ``[min_range_mm, max_range_mm]``.

    Colour: per-view exposure gain (log-normal) and white balance, Gaussian blur, gamma
    encoding (:func:`gamma_encode`), additive noise of standard deviation ``noise_sigma``
    (triangular distribution, :func:`_triangular_rgb`) and 8-bit quantisation.

    Each effect is switched by the config (``sensor`` of
    :func:`~mvpose_jax.data.synthetic.config.get_config`).

    Args:
      key: a ``jax.random.key``.
      surface: shading of the render.
      depth: (V, H, W) float32 noise-free depth, mm (0 = nothing hit).
      focal_x: (V,) focal lengths in pixels (the disparity model uses them).
      cfg: the ``sensor`` config with ``depth`` and ``color`` sub-dicts (an ``enabled`` flag
        each, plus the switches and parameters above).

    Returns:
      color (V, H, W, 3) uint8 RGB and depth (V, H, W) uint16 mm (0 = no reading).
    """
    return _sense(
        key,
        surface.color,
        depth,
        surface.cos_view,
        surface.albedo_luma,
        surface.ir_dropout,
        jnp.asarray(focal_x, jnp.float32),
        **sensor_statics(cfg),
    )


_sense = jax.jit(
    sense,
    static_argnames=("depth_enabled", "color_enabled", "dflags", "dparams", "cflags", "cparams"),
)
