"""The RGB-D part detector: a Flax NNX ResNet at output stride 8 with sigmoid part maps.

Public API:

* :func:`create_detector` (config -> model), :func:`load_detector` (checkpoint -> model,
  config), :func:`predict_scores` (model, normalised inputs -> (B, J, h, w) scores),
  :func:`predict_outputs` (the scores and, with the optional limb head, the limb fields).
* :func:`prepare_inputs` — colour/depth to normalised network input (see
  :mod:`mvpose_jax.detector.inputs` for the constants and the pixel <-> cell mapping:
  cell (r, c) is centred on network-input pixel (8c + 3.5, 8r + 3.5)).
* Training: :func:`mvpose_jax.detector.train.train`; weight import:
  :func:`mvpose_jax.detector.torch_import.load_torchvision_weights`.
* :mod:`mvpose_jax.detector.votes` — finer part maps from the location-refinement head.
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.detector.checkpoint import (
    ArchitectureMismatch,
    export_detector,
    load_detector,
    warm_start_detector,
)
from mvpose_jax.detector.inputs import (
    CELL_OFFSET,
    DEPTH_SCALE,
    RGB_MEAN,
    RGB_STD,
    cell_to_pixel,
    pixel_to_cell,
    prepare_inputs,
)
from mvpose_jax.detector.model import (
    ARCHITECTURES,
    MODALITY_CHANNELS,
    NUM_LIMBS,
    OUTPUT_STRIDE,
    ResNet18,
    ResNet34,
    ResNet50,
    ResNet101,
    ResNetDetector,
    ResNetTiny,
    create_detector,
    forward_logits,
    forward_outputs,
    output_shape,
    scores_from_logits,
)

__all__ = [
    "ARCHITECTURES",
    "ArchitectureMismatch",
    "CELL_OFFSET",
    "DEPTH_SCALE",
    "MODALITY_CHANNELS",
    "NUM_LIMBS",
    "OUTPUT_STRIDE",
    "RGB_MEAN",
    "RGB_STD",
    "ResNet18",
    "ResNet34",
    "ResNet50",
    "ResNet101",
    "ResNetDetector",
    "ResNetTiny",
    "cell_to_pixel",
    "create_detector",
    "export_detector",
    "forward_logits",
    "forward_outputs",
    "load_detector",
    "output_shape",
    "pixel_to_cell",
    "predict_outputs",
    "predict_scores",
    "prepare_inputs",
    "scores_from_logits",
    "shipped_detector_path",
    "load_shipped_detector",
    "warm_start_detector",
]

ASSETS = pathlib.Path(__file__).resolve().parents[1] / "assets"


def shipped_detector_path(modality: str = "rgbd") -> pathlib.Path:
    """Directory of the shipped weights-only detector for a modality ("rgbd", "rgb", "depth")."""
    if modality not in MODALITY_CHANNELS:
        raise ValueError(
            f"shipped_detector_path: modality must be one of "
            f"{sorted(MODALITY_CHANNELS)}, got {modality!r}"
        )
    return ASSETS / f"detector_{modality}"


def load_shipped_detector(modality: str = "rgbd"):
    """(model in eval mode, config) of the shipped detector of a modality."""
    path = shipped_detector_path(modality)
    if not (path / "config.json").exists():
        raise ValueError(f"load_shipped_detector: no shipped {modality} detector at {path}")
    return load_detector(path)


@jax.jit(static_argnums=0)
def _scores(graphdef, params, batch_stats, images):
    return scores_from_logits(forward_logits(graphdef, (params, batch_stats), images))


@jax.jit(static_argnums=0)
def _outputs(graphdef, params, batch_stats, images):
    out = forward_outputs(graphdef, (params, batch_stats), images)
    scores = scores_from_logits(out.pop("logits"))
    return {"scores": scores, **out}


def predict_outputs(model: ResNetDetector, images) -> dict:
    """Part scores and, when the model has the limb head, its limb fields.

    Args:
      model, images: as in :func:`predict_scores`.

    Returns:
      dict with ``"scores"`` (B, J, h, w) as :func:`predict_scores` and, only with
      ``model.limb_fields``, ``"limb_fields"`` (B, E, 2, h, w) float32: per edge of
      :data:`mvpose_jax.skeleton.TREE_EDGES` the (x, y) part affinity field on the same
      cells (the input :func:`mvpose_jax.pictorial.detect` takes as ``limb_fields``).
    """
    images = _checked_images(model, images, "predict_outputs")
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return _outputs(graphdef, params, batch_stats, jnp.asarray(images, jnp.float32))


def _checked_images(model: ResNetDetector, images, where: str):
    if isinstance(images, (list, tuple)):
        shapes = {tuple(np.shape(x)) for x in images}
        if len(shapes) != 1:
            raise ValueError(f"{where}: images of a batch must have one size, got {sorted(shapes)}")
        images = np.stack([np.asarray(x) for x in images])
    if np.ndim(images) != 4 or np.shape(images)[-1] != model.in_channels:
        raise ValueError(
            f"{where}: expected images (B, H, W, {model.in_channels}) for this "
            f"model, got shape {np.shape(images)}"
        )
    if np.dtype(images.dtype) == np.uint8:
        raise ValueError(
            f"{where}: images must be normalised float32 (use prepare_inputs), got uint8"
        )
    return images


def predict_scores(model: ResNetDetector, images) -> jax.Array:
    """Part score maps of a batch, in the model's current mode (eval after loading).

    Args:
      model: a detector (from :func:`create_detector` or :func:`load_detector`).
      images: (B, H, W, C) float32 network input from :func:`prepare_inputs` (C = 4 RGB-D,
        3 RGB, 1 depth), or a list of (H, W, C) arrays of one size.

    Returns:
      (B, J, ceil(H/8), ceil(W/8)) float32 scores in [0, 1]; cell (r, c) is centred on input
      pixel (8c + 3.5, 8r + 3.5). The limb fields of a model with the limb head:
      :func:`predict_outputs`.
    """
    images = _checked_images(model, images, "predict_scores")
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return _scores(graphdef, params, batch_stats, jnp.asarray(images, jnp.float32))
