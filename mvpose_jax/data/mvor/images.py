"""MVOR's colour and depth PNGs, read with their checks and written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

__all__ = ["read_color", "read_depth", "write_png_atomic"]


def _read_png(path, kind: str, dtype, channels: int, expected: str) -> np.ndarray:
    """Reads a PNG unchanged and checks its dtype and channel count (1 = a 2-D image)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MVOR {kind} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode {kind} image {path}")
    ok_shape = img.ndim == 2 if channels == 1 else (img.ndim == 3 and img.shape[2] == channels)
    if img.dtype != dtype or not ok_shape:
        raise ValueError(
            f"{kind} image {path}: expected {expected}, got dtype {img.dtype} shape {img.shape}"
        )
    return img


def read_color(path: str | os.PathLike) -> np.ndarray:
    """Reads an 8-bit colour PNG as (H, W, 3) uint8 RGB.

    Raises:
      FileNotFoundError: naming the file when it does not exist.
      ValueError: naming the file when it cannot be decoded or is not 8-bit 3-channel.
    """
    img = _read_png(path, "colour", np.uint8, 3, "8-bit 3-channel")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """Reads a 16-bit depth PNG as (H, W) uint16 millimetres (0 = no reading).

    Raises:
      FileNotFoundError: naming the file when it does not exist.
      ValueError: naming the file when it cannot be decoded or is not 16-bit 1-channel.
    """
    return _read_png(path, "depth", np.uint16, 1, "16-bit single-channel")


def write_png_atomic(path: Path, image: np.ndarray) -> None:
    """Writes ``image`` (OpenCV channel order) as a PNG through a temporary file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"cannot write image {path}")
    os.replace(tmp, path)
