"""Datasets in the layout of MVOR (CAMMA's multi-view RGB-D OR dataset): read and written.

- :mod:`~mvpose_jax.data.mvor.schema`: image and frame ids, required keys, categories.
- :mod:`~mvpose_jax.data.mvor.calibration`: ``cameras_info`` / ``camParams`` ↔ :class:`Rig`.
- :mod:`~mvpose_jax.data.mvor.images`: colour and depth PNGs.
- :mod:`~mvpose_jax.data.mvor.dataset`: :class:`MVORDataset`, :func:`load_mvor`.
- :mod:`~mvpose_jax.data.mvor.writer`: :class:`MVORWriter`.

The layout, the annotation keys and the calibration forms: docs/data.md.
"""

from mvpose_jax.data.mvor.calibration import camparams_from_rig, rig_from_camparams
from mvpose_jax.data.mvor.dataset import MVORDataset, load_mvor
from mvpose_jax.data.mvor.images import read_color, read_depth
from mvpose_jax.data.mvor.schema import (
    CAM_FACTOR,
    DAY_FACTOR,
    MVOR_NUM_POINTS3D,
    image_id_of,
    multiview_id,
    parse_image_id,
)
from mvpose_jax.data.mvor.writer import MVORWriter

__all__ = [
    "CAM_FACTOR",
    "DAY_FACTOR",
    "MVOR_NUM_POINTS3D",
    "MVORDataset",
    "MVORWriter",
    "camparams_from_rig",
    "image_id_of",
    "load_mvor",
    "multiview_id",
    "parse_image_id",
    "read_color",
    "read_depth",
    "rig_from_camparams",
]
