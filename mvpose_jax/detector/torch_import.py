"""Import of torchvision ResNet weights (``resnet18/34/50/101`` state dicts) into the detector."""

from __future__ import annotations

import pathlib
import re

import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.detector.model import ResNetDetector


def read_state_dict(path) -> dict[str, np.ndarray]:
    """Reads a torchvision state dict from ``.pth``/``.pt`` (needs torch) or ``.npz``."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"read_state_dict: {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    if suffix in (".pth", ".pt"):
        try:
            import torch  # optional: only .pth / .pt files need it
        except ImportError as e:
            raise ValueError(
                f"read_state_dict: {path} is a torch file but torch is not "
                "installed; convert it to .npz with the same keys"
            ) from e
        sd = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        return {k: v.detach().cpu().numpy() for k, v in sd.items() if hasattr(v, "detach")}
    raise ValueError(f"read_state_dict: {path} must end in .pth, .pt or .npz")


_BN = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}


def _stem_kernel(w: np.ndarray, in_channels: int) -> np.ndarray:
    """(O, 3, 7, 7) torch RGB filters -> (7, 7, C, O) for C input channels."""
    if w.shape[1] != 3:
        raise ValueError(f"torchvision stem conv1.weight must have 3 input channels, got {w.shape}")
    mean = w.mean(axis=1, keepdims=True)
    w = {3: w, 4: np.concatenate([w, mean], 1), 1: mean}[in_channels]
    return np.transpose(w, (2, 3, 1, 0))


def _target(model: ResNetDetector, key: str):
    """(module, attribute) of our model for a torchvision key, or None to skip it."""
    parts = key.split(".")
    if parts[0] in ("fc",) or parts[-1] == "num_batches_tracked":
        return None
    if parts[0] in ("conv1", "bn1"):
        mod = model.stem_conv if parts[0] == "conv1" else model.stem_bn
        return mod, parts[0], parts[1]
    m = re.fullmatch(r"layer(\d)", parts[0])
    if not m:
        raise ValueError(f"load_torchvision_weights: unexpected key {key!r}")
    k, i = int(m.group(1)) - 1, int(parts[1])
    if k >= len(model.stages) or i >= len(model.stages[k]):
        raise ValueError(
            f"load_torchvision_weights: key {key!r} has no block in this model "
            f"(stage sizes {[len(s) for s in model.stages]})"
        )
    blk = model.stages[k][i]
    if parts[2] == "downsample":
        name = "downsample_conv" if parts[3] == "0" else "downsample_bn"
        mod = getattr(blk, name)
        kind = "conv1" if parts[3] == "0" else "bn1"
        if mod is None:
            raise ValueError(
                f"load_torchvision_weights: key {key!r} but this block has no downsample"
            )
        return mod, kind, parts[4]
    if not hasattr(blk, parts[2]):
        raise ValueError(
            f"load_torchvision_weights: key {key!r} has no layer in this model "
            f"(block type {type(blk).__name__})"
        )
    return getattr(blk, parts[2]), parts[2], parts[3]


def load_torchvision_weights(model: ResNetDetector, state_dict_or_path) -> ResNetDetector:
    """Copies torchvision ResNet weights into ``model`` in place (and returns it).

    Args:
      model: a detector of the same depth and block type and ``width`` 64 (the shapes of
        the backbone must match the state dict's).
      state_dict_or_path: a dict of arrays (torch tensors or NumPy) or a file path (see
        :func:`read_state_dict`).

    Raises:
      ValueError: missing or extra backbone keys, or a shape mismatch (naming the key).
    """
    if isinstance(state_dict_or_path, (str, pathlib.Path)):
        sd = read_state_dict(state_dict_or_path)
    else:
        sd = {
            k: (v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v))
            for k, v in state_dict_or_path.items()
        }
    seen = set()
    for key, value in sd.items():
        tgt = _target(model, key)
        if tgt is None:
            continue
        mod, kind, field = tgt
        value = np.asarray(value, np.float32)
        if kind.startswith("conv"):
            if field != "weight":
                raise ValueError(f"load_torchvision_weights: unexpected key {key!r}")
            var = mod.kernel
            arr = (
                _stem_kernel(value, model.in_channels)
                if key == "conv1.weight"
                else np.transpose(value, (2, 3, 1, 0))
            )
        else:
            if field not in _BN:
                raise ValueError(f"load_torchvision_weights: unexpected key {key!r}")
            var = getattr(mod, _BN[field])
            arr = value
        if tuple(arr.shape) != tuple(var.shape):
            raise ValueError(
                f"load_torchvision_weights: {key} has shape {value.shape}, which "
                f"maps to {arr.shape} but the model needs {tuple(var.shape)} "
                "(another depth or width?)"
            )
        var.set_value(jnp.asarray(arr, var.dtype))
        seen.add(id(var))
    expected = {
        id(v)
        for path, v in nnx.iter_graph(model)
        if isinstance(v, nnx.Variable) and not _is_head(path)
    }
    missing = len(expected - seen)
    if missing:
        raise ValueError(
            f"load_torchvision_weights: the state dict leaves {missing} backbone "
            "arrays of the model unset (another depth?)"
        )
    return model


def _is_head(path) -> bool:
    return bool(path) and str(path[0]) in ("head", "locref_head")
