"""Input normalisation of the detector and the mapping between image pixels and score cells."""

from __future__ import annotations

import cv2
import numpy as np

from mvpose_jax.detector.model import MODALITY_CHANNELS, OUTPUT_STRIDE

# RGB is normalised as ``(rgb / 255 - RGB_MEAN) / RGB_STD`` (ImageNet statistics, which
# imported torchvision weights expect); RGB-D is the 3 RGB channels, then depth.
RGB_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], np.float32)
DEPTH_SCALE = 1.0e-3  # mm -> m; a missing reading (0 mm) stays exactly 0
#: offset of a cell centre inside its 8x8 block, network-input pixels: score cell (r, c) is
#: centred on network-input pixel (8c + 3.5, 8r + 3.5).
CELL_OFFSET = (OUTPUT_STRIDE - 1) / 2.0


def cell_to_pixel(cells, scale: float = 1.0) -> np.ndarray:
    """Cell coordinates (..., 2) as (c, r) -> original-image pixels (..., 2) as (u, v).

    Args:
      cells: (..., 2) column, row of the score map (may be fractional).
      scale: the input scale the network ran at (network pixels = scale * image pixels).
    """
    cells = np.asarray(cells, np.float64)
    return (OUTPUT_STRIDE * cells + CELL_OFFSET) / float(scale)


def pixel_to_cell(uv, scale: float = 1.0) -> np.ndarray:
    """Original-image pixels (..., 2) as (u, v) -> fractional cells (..., 2) as (c, r).

    The inverse of :func:`cell_to_pixel`; round to get the nearest cell.
    """
    uv = np.asarray(uv, np.float64)
    return (uv * float(scale) - CELL_OFFSET) / OUTPUT_STRIDE


def _scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """Network-input size (rounded to the nearest pixel) of an image resized by ``scale``."""
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    return max(1, int(round(height * scale))), max(1, int(round(width * scale)))


def _color_formula(color) -> np.ndarray:
    return ((np.asarray(color, np.float32) / 255.0) - RGB_MEAN) / RGB_STD


#: :func:`normalize_color` of every uint8 value per channel, (1, 256, 3) float32: a uint8
#: image is normalised by one table look-up (``cv2.LUT``), bit for bit the formula's values.
_COLOR_LUT = _color_formula(np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, 1))[None]
#: the same table with a fourth channel (0), for writing RGB-D input in one contiguous pass.
_COLOR_LUT4 = np.concatenate([_COLOR_LUT, np.zeros((1, 256, 1), np.float32)], -1)


def normalize_color(color: np.ndarray) -> np.ndarray:
    """(..., 3) RGB -> float32 ImageNet-normalised, ``(rgb / 255 - RGB_MEAN) / RGB_STD``.

    uint8 images go through a look-up table (one pass, no float temporaries; about 4x
    faster on a 640 x 480 image than the three float passes of the formula, which any
    other dtype takes).
    """
    color = np.asarray(color)
    if color.dtype == np.uint8 and color.ndim >= 1 and color.shape[-1] == 3 and color.size:
        flat = np.ascontiguousarray(color).reshape(-1, 1, 3)
        return cv2.LUT(flat, _COLOR_LUT).reshape(color.shape)
    return _color_formula(color)


#: depth normalisations: "metres" (``mm / 1000``) or "centred" (metres minus the median of
#: the view's valid readings, which removes the camera's distance to the scene).
_DEPTH_NORMS = ("metres", "centred")


def reference_depth(depth: np.ndarray) -> float:
    """Median of the valid (non-zero) readings of one depth image, mm (0 when there are none)."""
    d = np.asarray(depth)
    valid = d[d > 0]
    return float(np.median(valid)) if valid.size else 0.0


def normalize_depth(depth: np.ndarray, norm: str = "metres", ref_mm=None) -> np.ndarray:
    """(...) depth in mm -> (..., 1) float32 network channel, exactly 0 where there is no reading.

    Args:
      depth: depth in mm, 0 = no reading.
      norm: "metres" (``mm / 1000``) or "centred" (``(mm - ref_mm) / 1000``).
      ref_mm: for "centred", the view's reference depth (:func:`reference_depth`), a scalar
        or an array broadcasting against ``depth``; computed from ``depth`` when None (one
        image).
    """
    if norm not in _DEPTH_NORMS:
        raise ValueError(f"normalize_depth: norm must be one of {_DEPTH_NORMS}, got {norm!r}")
    d = np.asarray(depth, np.float32)
    if norm == "metres":
        return (d * DEPTH_SCALE)[..., None]
    if ref_mm is None:
        ref_mm = reference_depth(d)
    out = np.where(d > 0, (d - np.float32(ref_mm)) * DEPTH_SCALE, 0.0).astype(np.float32)
    return out[..., None]


def _write_color(img: np.ndarray, dst: np.ndarray) -> None:
    """:func:`normalize_color` of a (h, w, 3) image into the first three channels of
    ``dst``, a contiguous (h, w, C) float32 slot. For uint8 RGB-D input (C = 4) the table
    lookup writes all four channels in one contiguous pass (the fourth is overwritten by
    depth afterwards), which is faster than a strided copy into three of them."""
    if dst.shape[-1] == 4 and img.dtype == np.uint8:
        rgba = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2RGBA)
        cv2.LUT(rgba.reshape(-1, 1, 4), _COLOR_LUT4, dst=dst.reshape(-1, 1, 4))
    else:
        dst[..., :3] = normalize_color(img)


def _stack(arrs, name: str, ndim_one: int) -> np.ndarray:
    if isinstance(arrs, np.ndarray):
        a = arrs
    else:
        arrs = list(arrs)
        shapes = {tuple(np.shape(x)) for x in arrs}
        if len(shapes) > 1:
            raise ValueError(
                f"prepare_inputs: all {name} images of a batch must have the same "
                f"size, got shapes {sorted(shapes)}"
            )
        a = np.stack([np.asarray(x) for x in arrs]) if arrs else np.zeros((0,))
    if a.ndim == ndim_one:
        a = a[None]
    return a


def prepare_inputs(
    color, depth, modality: str = "rgbd", scale: float = 1.0, depth_norm: str = "metres"
) -> np.ndarray:
    """Resizes and normalises a batch of images into network input (host side, NumPy).

    Args:
      color: (B, H, W, 3) uint8 RGB (or a list of (H, W, 3)); may be None for "depth".
      depth: (B, H, W) uint16 mm, 0 = no reading (or a list); may be None for "rgb".
      modality: "rgbd" (C = 4: RGB then depth), "rgb" (C = 3) or "depth" (C = 1).
      scale: resize factor (the paper trains and tests at 0.85); colour uses area/linear
        interpolation, depth nearest-neighbour so missing readings never blend with valid
        ones.
      depth_norm: :data:`_DEPTH_NORMS` (the detector's ``config.data.depth_norm``; use
        :func:`inputs_for` to take every setting from a detector's config).

    Returns:
      (B, round(H*scale), round(W*scale), C) float32.
    """
    if modality not in MODALITY_CHANNELS:
        raise ValueError(
            f"prepare_inputs: modality must be one of {sorted(MODALITY_CHANNELS)}, got {modality!r}"
        )
    parts = []
    size = None
    if modality in ("rgbd", "rgb"):
        if color is None:
            raise ValueError(f"prepare_inputs: modality {modality!r} needs color images")
        c = _stack(color, "color", 3)
        if c.ndim != 4 or c.shape[-1] != 3:
            raise ValueError(f"prepare_inputs: color must be (B, H, W, 3), got {c.shape}")
        size = c.shape[1:3]
        parts.append(c)
    if modality in ("rgbd", "depth"):
        if depth is None:
            raise ValueError(f"prepare_inputs: modality {modality!r} needs depth images")
        d = _stack(depth, "depth", 2)
        if d.ndim != 3:
            raise ValueError(f"prepare_inputs: depth must be (B, H, W), got {d.shape}")
        if size is not None and (d.shape[1:3] != size or d.shape[0] != parts[0].shape[0]):
            raise ValueError(
                f"prepare_inputs: color {parts[0].shape} and depth {d.shape} batches differ in size"
            )
        size = d.shape[1:3]
        parts.append(d)
    h, w = _scaled_size(size[0], size[1], scale)
    # Every view is written into one preallocated batch (no per-view concatenation, stack
    # and cast), colour by the look-up table of normalize_color.
    out = np.empty((parts[0].shape[0], h, w, MODALITY_CHANNELS[modality]), np.float32)
    for b in range(out.shape[0]):
        if modality in ("rgbd", "rgb"):
            img = parts[0][b]
            if (h, w) != tuple(size):
                interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
                img = cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=interp)
            _write_color(img, out[b])
        if modality in ("rgbd", "depth"):
            dep = parts[-1][b]
            if (h, w) != tuple(size):
                dep = cv2.resize(np.ascontiguousarray(dep), (w, h), interpolation=cv2.INTER_NEAREST)
            out[b, ..., -1:] = normalize_depth(dep, depth_norm)
    return out


def inputs_for(config, color, depth) -> np.ndarray:
    """:func:`prepare_inputs` with the modality, scale and depth normalisation of a detector's
    config (``load_detector`` returns it beside the model)."""
    data = config["data"] if isinstance(config, dict) else config.data
    get = data.get if hasattr(data, "get") else lambda k, d=None: getattr(data, k, d)
    return prepare_inputs(
        color,
        depth,
        get("modality"),
        float(get("scale")),
        get("depth_norm", "metres") or "metres",
    )
