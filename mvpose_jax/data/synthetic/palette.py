"""Scenery part codes and the colour palettes of the synthetic operating room."""

from __future__ import annotations

import numpy as np

__all__ = [
    "DRAPE_PALETTE",
    "FLOOR_PALETTE",
    "GOWN_PALETTE",
    "METAL",
    "ROOM_PARTS",
    "SCENERY_PARTS",
    "SKIN_PALETTE",
    "WALL_PALETTE",
    "pick_colour",
]

#: scenery part codes (people use :data:`body.PARTS`).
SCENERY_PARTS: dict[str, int] = {
    "floor": 20,
    "ceiling": 21,
    "wall": 22,
    "table": 23,
    "drape": 24,
    "anaesthesia": 25,
    "monitor": 26,
    "instrument_table": 27,
    "iv_pole": 28,
    "c_arm": 29,
    "lamp": 30,
    "instrument": 31,
}
ROOM_PARTS = (SCENERY_PARTS["floor"], SCENERY_PARTS["ceiling"]) + (SCENERY_PARTS["wall"],) * 4

# Overlapping palettes (linear RGB): gowns, drapes and walls share blue-green-grey hues so
# colour alone does not separate people from their surroundings.
GOWN_PALETTE = np.array(
    [
        [0.16, 0.36, 0.46],
        [0.20, 0.45, 0.42],
        [0.30, 0.50, 0.62],
        [0.12, 0.25, 0.40],
        [0.35, 0.52, 0.45],
        [0.45, 0.55, 0.62],
        [0.14, 0.30, 0.28],
        [0.55, 0.62, 0.66],
        [0.26, 0.40, 0.52],
    ]
)
DRAPE_PALETTE = np.array(
    [
        [0.14, 0.32, 0.44],
        [0.18, 0.42, 0.40],
        [0.28, 0.46, 0.58],
        [0.12, 0.28, 0.35],
        [0.35, 0.50, 0.48],
    ]
)
WALL_PALETTE = np.array(
    [
        [0.45, 0.58, 0.56],
        [0.55, 0.62, 0.64],
        [0.36, 0.50, 0.52],
        [0.62, 0.66, 0.62],
        [0.40, 0.52, 0.60],
        [0.50, 0.55, 0.50],
    ]
)
FLOOR_PALETTE = np.array(
    [[0.30, 0.34, 0.34], [0.25, 0.32, 0.30], [0.38, 0.40, 0.38], [0.22, 0.27, 0.30]]
)
METAL = np.array([0.55, 0.57, 0.58])
SKIN_PALETTE = np.array(
    [
        [0.62, 0.43, 0.33],
        [0.50, 0.33, 0.24],
        [0.33, 0.21, 0.14],
        [0.70, 0.52, 0.42],
        [0.42, 0.28, 0.20],
    ]
)


def pick_colour(rng: np.random.Generator, palette: np.ndarray, jitter: float) -> np.ndarray:
    """A colour of ``palette`` (K, 3), each channel scaled by 1 + N(0, jitter), in [0, 1]."""
    c = palette[rng.integers(len(palette))]
    return np.clip(c * (1.0 + rng.normal(0.0, jitter, 3)), 0.0, 1.0)
