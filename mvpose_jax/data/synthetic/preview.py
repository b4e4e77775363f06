"""Contact sheets: colour with ground-truth skeletons, and colour-mapped depth, per view."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from mvpose_jax.data.types import MultiViewFrame
from mvpose_jax.geometry import Rig
from mvpose_jax.skeleton import DRAW_EDGES

_COLORS = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
]


def colorize_depth(depth: np.ndarray, lo: float = 500.0, hi: float = 6000.0) -> np.ndarray:
    """(H, W) uint16 mm → (H, W, 3) uint8 RGB (turbo colour map; black = no reading)."""
    d = np.asarray(depth, np.float64)
    t = np.clip((d - lo) / (hi - lo), 0, 1)
    rgb = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where((d > 0)[..., None], rgb, 0).astype(np.uint8)


def draw_skeletons(color: np.ndarray, persons, thickness: int = 2) -> np.ndarray:
    """Draws 2D annotations (list of Person2D of one view) on an RGB image (copy)."""
    img = np.ascontiguousarray(color.copy())
    for k, p in enumerate(persons):
        c = _COLORS[(p.person_id if p.person_id >= 0 else k) % len(_COLORS)]
        if p.role == "patient":
            c = (200, 200, 200)
        x, y, w, h = (int(round(t)) for t in p.bbox)
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), c, 1)
        if p.only_bbox:
            continue
        kp = p.keypoints
        for a, b in DRAW_EDGES:
            if kp[a, 2] > 0 and kp[b, 2] > 0:
                cv2.line(
                    img,
                    (int(round(kp[a, 0])), int(round(kp[a, 1]))),
                    (int(round(kp[b, 0])), int(round(kp[b, 1]))),
                    c,
                    thickness,
                    cv2.LINE_AA,
                )
        for u, v, vis in kp:
            if vis > 0:
                cv2.circle(
                    img,
                    (int(round(u)), int(round(v))),
                    thickness + 2,
                    c,
                    -1 if vis == 2 else 1,
                    cv2.LINE_AA,
                )
    return img


def contact_sheet(
    frames: list[MultiViewFrame], path: str | os.PathLike, *, tile_width: int = 320
) -> Path:
    """Writes a PNG: one row per frame, per view the annotated colour image and the depth.

    Args:
      frames: frames with ``color`` and ``depth`` loaded.
      path: output PNG.
      tile_width: width of each image in the sheet (downscaled, aspect kept).
    """
    if not frames:
        raise ValueError("contact_sheet: no frames")
    rows = []
    for fr in frames:
        if fr.color is None or fr.depth is None:
            raise ValueError(f"contact_sheet: frame {fr.frame_id} has no images")
        tiles = []
        for v in range(fr.num_views):
            people = fr.persons2d[v] if fr.persons2d else []
            col = draw_skeletons(fr.color[v], people)
            dep = colorize_depth(fr.depth[v])
            h, w = col.shape[:2]
            th = int(round(tile_width * h / w))
            for im in (col, dep):
                tiles.append(cv2.resize(im, (tile_width, th), interpolation=cv2.INTER_AREA))
        gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
        row = []
        for t in tiles:
            row += [t, gap]
        rows.append(np.concatenate(row[:-1], axis=1))
        rows.append(np.full((4, rows[-1].shape[1], 3), 255, np.uint8))
    sheet = np.concatenate(rows[:-1], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise ValueError(f"contact_sheet: could not write {path}")
    return path


__all__ = ["colorize_depth", "contact_sheet", "draw_skeletons", "Rig"]
