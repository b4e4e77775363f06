"""Sampling of images / maps at sub-pixel points, with validity masks."""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np

from mvpose_jax.geometry import in_image_bounds
from mvpose_jax.ops._tracing import count_trace

__all__ = ["bilinear_sample", "nearest_sample"]


def _check(image, points, invalid_value):
    image = jnp.asarray(image)
    points = jnp.asarray(points)
    if image.ndim not in (2, 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image must be non-empty, got shape {image.shape}")
    if points.ndim < 1 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (..., 2) as (u, v), got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating) and not jnp.issubdtype(
        points.dtype, jnp.integer
    ):
        raise ValueError(f"points must be numeric, got dtype {points.dtype}")
    if invalid_value is not None:
        if isinstance(invalid_value, (jax.Array, np.ndarray)) and np.ndim(invalid_value) == 0:
            if isinstance(invalid_value, jax.core.Tracer):
                raise ValueError(
                    "invalid_value must be a concrete number or None, not a traced value"
                )
            invalid_value = np.asarray(invalid_value).item()
        if not isinstance(invalid_value, numbers.Number) or isinstance(invalid_value, bool):
            raise ValueError(f"invalid_value must be a number or None, got {invalid_value!r}")
        if invalid_value != invalid_value:
            raise ValueError("invalid_value must not be NaN (NaN never compares equal)")
    return image, points.astype(jnp.float32), invalid_value


def _missing(pixels, invalid_value, channels: bool):
    if invalid_value is None:
        return None
    bad = pixels == jnp.asarray(invalid_value, pixels.dtype)
    return jnp.any(bad, axis=-1) if channels else bad


def _bilinear_impl(image, points, *, invalid_value):
    count_trace("bilinear_sample")
    h, w = image.shape[:2]
    channels = image.ndim == 3
    u, v = points[..., 0], points[..., 1]
    valid = in_image_bounds(u, v, w, h)  # False for NaN as well
    u = jnp.where(valid, u, 0.0)
    v = jnp.where(valid, v, 0.0)
    x0 = jnp.clip(jnp.floor(u), 0, max(w - 2, 0)).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(v), 0, max(h - 2, 0)).astype(jnp.int32)
    x1 = jnp.minimum(x0 + 1, w - 1)
    y1 = jnp.minimum(y0 + 1, h - 1)
    fx = u - x0.astype(jnp.float32)
    fy = v - y0.astype(jnp.float32)
    corners = (
        (y0, x0, (1 - fy) * (1 - fx)),
        (y0, x1, (1 - fy) * fx),
        (y1, x0, fy * (1 - fx)),
        (y1, x1, fy * fx),
    )
    total = 0.0
    for yy, xx, wt in corners:
        pix = image[yy, xx]
        missing = _missing(pix, invalid_value, channels)
        if missing is not None:
            # Only pixels with a non-zero weight contribute, so a point on a pixel centre
            # next to a missing pixel stays valid.
            valid = valid & ~(missing & (wt > 0))
        pixf = pix.astype(jnp.float32)
        total = total + (wt[..., None] * pixf if channels else wt * pixf)
    mask = valid[..., None] if channels else valid
    return jnp.where(mask, total, 0.0), valid


def _nearest_impl(image, points, *, invalid_value):
    count_trace("nearest_sample")
    h, w = image.shape[:2]
    channels = image.ndim == 3
    u, v = points[..., 0], points[..., 1]
    valid = in_image_bounds(u, v, w, h)
    # Round half up: floor(x + 0.5).
    x = jnp.clip(jnp.floor(jnp.where(valid, u, 0.0) + 0.5), 0, w - 1).astype(jnp.int32)
    y = jnp.clip(jnp.floor(jnp.where(valid, v, 0.0) + 0.5), 0, h - 1).astype(jnp.int32)
    pix = image[y, x]
    missing = _missing(pix, invalid_value, channels)
    if missing is not None:
        valid = valid & ~missing
    mask = valid[..., None] if channels else valid
    return jnp.where(mask, pix, jnp.zeros((), pix.dtype)), valid


_bilinear = jax.jit(_bilinear_impl, static_argnames=("invalid_value",))
_nearest = jax.jit(_nearest_impl, static_argnames=("invalid_value",))


def bilinear_sample(image, points, *, invalid_value=None):
    """Bilinear interpolation of an image at sub-pixel points.

    Args:
      image: (H, W) or (H, W, C) numeric map (e.g. a score map or depth in millimetres).
      points: (..., 2) float pixel coordinates (u, v) = (column, row), pixel centres at
        integers.
      invalid_value: optional number marking missing pixels (e.g. 0 for missing depth).
        A point is invalid when any pixel with non-zero bilinear weight holds it (for
        (H, W, C) images: when any channel of such a pixel equals it).

    Returns:
      ``(values, valid)``: values (...) or (..., C) float32, 0 where invalid (never NaN);
      valid (...) bool, False outside [0, W-1] x [0, H-1], for non-finite points, and on
      missing values.

    Raises:
      ValueError: on bad shapes or a non-numeric / NaN ``invalid_value``.
    """
    image, points, invalid_value = _check(image, points, invalid_value)
    return _bilinear(image, points, invalid_value=invalid_value)


def nearest_sample(image, points, *, invalid_value=None):
    """Nearest-pixel sampling with the conventions of :func:`bilinear_sample`.

    The pixel is (floor(v + 0.5), floor(u + 0.5)) (halves round up).

    Args:
      image: (H, W) or (H, W, C) map.
      points: (..., 2) float (u, v) pixel coordinates.
      invalid_value: optional number marking missing pixels.

    Returns:
      ``(values, valid)``: values (...) or (..., C) in the image's dtype, 0 where invalid;
      valid (...) bool, False outside [0, W-1] x [0, H-1] or on a missing pixel.
    """
    image, points, invalid_value = _check(image, points, invalid_value)
    return _nearest(image, points, invalid_value=invalid_value)
