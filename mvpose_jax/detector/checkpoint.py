"""Orbax checkpoints of the detector: resumable training states and weights-only exports."""

from __future__ import annotations

import json
import pathlib

import jax
import ml_collections
import orbax.checkpoint as ocp
from absl import logging
from flax import nnx

from mvpose_jax.detector.model import create_detector
from mvpose_jax.detector.state import abstract_model_state, abstract_train_state, config_to_dict

__all__ = [
    "ARCH_KEYS",
    "ArchitectureMismatch",
    "TrainCheckpoints",
    "architecture_of",
    "check_architecture",
    "export_detector",
    "load_detector",
    "warm_start_detector",
]

#: config entries that decide the parameter shapes; a checkpoint must agree on them.
ARCH_KEYS = (
    ("model", "arch"),
    ("model", "width"),
    ("model", "locref"),
    ("model", "limb_fields"),
    ("model", "backbone_stride"),
    ("model", "decoder_width"),
    ("data", "modality"),
)
#: the values of ARCH_KEYS that configs written before the key existed mean.
_ARCH_DEFAULTS = {
    "locref": False,
    "limb_fields": False,
    "backbone_stride": 8,
    "decoder_width": 64,
}
#: the ARCH_KEYS a warm start may change: the optional heads (added or dropped), and the
#: backbone's stride and decoder (the stages' weights keep their shapes; a new decoder
#: starts from its initialisation).
HEAD_KEYS = (
    "model.locref",
    "model.limb_fields",
    "model.backbone_stride",
    "model.decoder_width",
)


class ArchitectureMismatch(ValueError):
    """A checkpoint was written for another architecture than the one requested."""


def architecture_of(config) -> dict:
    """The shape-deciding entries of a config, as a flat dict."""
    cfg = config_to_dict(config)
    out = {}
    for sec, key in ARCH_KEYS:
        out[f"{sec}.{key}"] = cfg.get(sec, {}).get(key, _ARCH_DEFAULTS.get(key))
    if out["model.backbone_stride"] == 8:  # no decoder: its width shapes nothing
        out["model.decoder_width"] = None
    return out


def check_architecture(stored: dict, expected, where: str) -> None:
    """Raises :class:`ArchitectureMismatch` listing the differences of two configs' shapes."""
    a, b = architecture_of(stored), architecture_of(expected)
    if a != b:
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        raise ArchitectureMismatch(
            f"{where} was written for another architecture: "
            + ", ".join(
                f"{k}={s!r} in the checkpoint vs {e!r} requested" for k, (s, e) in diff.items()
            )
        )


def _with_sharding(abstract, sharding):
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract
    )


class TrainCheckpoints:
    """A ``CheckpointManager`` over ``directory`` for full training states.

    Args:
      directory: where the numbered step directories live.
      max_to_keep: how many steps to keep (older ones are deleted).
    """

    def __init__(self, directory, max_to_keep: int = 3):
        self.directory = pathlib.Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory,
            item_names=("state", "config"),
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
        )

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, config) -> None:
        """Saves a state pytree and the config at ``step`` (asynchronously; :meth:`close`
        waits for the writes to finish)."""
        self.manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(config_to_dict(config))
            ),
        )

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()

    def restore_config(self, step: int) -> dict:
        try:
            out = self.manager.restore(
                int(step), args=ocp.args.Composite(config=ocp.args.JsonRestore())
            )
        except Exception as e:  # orbax raises many kinds; name the step
            raise ValueError(
                f"checkpoint step {step} in {self.directory} is corrupt or "
                f"incomplete (config unreadable: {type(e).__name__}: {e})"
            ) from e
        return out["config"]

    def restore(self, step: int, abstract_state, config, sharding=None):
        """Restores ``step`` into the structure of ``abstract_state``.

        Args:
          step: which step.
          abstract_state: the state pytree of ShapeDtypeStructs (from ``nnx.eval_shape`` and
            ``jax.eval_shape`` of the optimiser init).
          config: the config the caller trains with; the checkpoint's architecture must match.
          sharding: the sharding every restored array gets (default: the first device).

        Raises:
          ArchitectureMismatch: the checkpoint is of another architecture.
          ValueError: unknown step or a corrupt step.
        """
        if step not in self.all_steps():
            raise ValueError(
                f"no checkpoint step {step} in {self.directory}; available: {self.all_steps()}"
            )
        stored = self.restore_config(step)
        check_architecture(stored, config, f"checkpoint step {step} in {self.directory}")
        target = _with_sharding(abstract_state, sharding)
        try:
            out = self.manager.restore(
                int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore(target))
            )
        except Exception as e:
            raise ValueError(
                f"checkpoint step {step} in {self.directory} is corrupt or "
                f"incomplete: {type(e).__name__}: {e}"
            ) from e
        return out["state"]

    def restore_latest(self, abstract_state, config, sharding=None):
        """Restores the newest step that restores; returns (step, state) or (None, None).

        A step that fails for another reason than its architecture is logged and skipped.
        """
        for step in reversed(self.all_steps()):
            try:
                return step, self.restore(step, abstract_state, config, sharding)
            except ArchitectureMismatch:
                raise
            except ValueError as e:
                logging.error("skipping checkpoint step %d: %s", step, e)
        return None, None


def export_detector(model: nnx.Module, config, out_dir) -> pathlib.Path:
    """Writes a weights-only checkpoint (no optimiser state) and its config.

    Args:
      model: a trained :class:`~mvpose_jax.detector.model.ResNetDetector`.
      config: its config (saved as ``config.json``).
      out_dir: destination directory (replaced when it exists).
    """
    out = pathlib.Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(out / "weights", {"params": params, "batch_stats": batch_stats}, force=True)
    ckpt.wait_until_finished()
    ckpt.close()
    (out / "config.json").write_text(json.dumps(config_to_dict(config), indent=2, sort_keys=True))
    return out


def load_detector(checkpoint_dir, config=None):
    """Loads a detector in eval mode from an export or a training checkpoint directory.

    Args:
      checkpoint_dir: a weights-only export (``config.json`` + ``weights/``), a training
        workdir's ``checkpoints/`` directory (its newest step is used), or a training workdir.
      config: optional expected config; when given, the checkpoint's architecture must match.

    Returns:
      (model, config) — the model in eval mode and the checkpoint's config as a ConfigDict.

    Raises:
      ArchitectureMismatch: an architecture other than ``config``'s.
      ValueError: missing or corrupt checkpoint.
    """
    path = pathlib.Path(checkpoint_dir).absolute()
    if not path.exists():
        raise ValueError(f"load_detector: {path} does not exist")
    if (path / "config.json").exists() and (path / "weights").exists():
        stored = json.loads((path / "config.json").read_text())
        if config is not None:
            check_architecture(stored, config, f"detector checkpoint {path}")
        graphdef, abs_params, abs_bs = abstract_model_state(stored)
        target = _with_sharding({"params": abs_params, "batch_stats": abs_bs}, None)
        ckpt = ocp.StandardCheckpointer()
        try:
            state = ckpt.restore(path / "weights", target)
        except Exception as e:
            raise ValueError(
                f"load_detector: {path} is corrupt or was written for another "
                f"architecture: {type(e).__name__}: {e}"
            ) from e
        finally:
            ckpt.close()
        params, batch_stats = state["params"], state["batch_stats"]
    else:
        ckdir = path / "checkpoints" if (path / "checkpoints").is_dir() else path
        mgr = TrainCheckpoints(ckdir)
        try:
            step = mgr.latest_step()
            if step is None:
                raise ValueError(f"load_detector: no detector checkpoint in {path}")
            stored = mgr.restore_config(step)
            if config is not None:
                check_architecture(stored, config, f"detector checkpoint {ckdir} step {step}")
            graphdef, abs_params, abs_bs = abstract_model_state(stored)
            stored_cfg = ml_collections.ConfigDict(stored)
            full = mgr.restore(step, abstract_train_state(stored_cfg), stored_cfg)
        finally:
            mgr.close()
        params, batch_stats = full["params"], full["batch_stats"]
    model = nnx.merge(graphdef, params, batch_stats)
    model.eval()
    return model, ml_collections.ConfigDict(stored)


def warm_start_detector(config, checkpoint_dir):
    """The detector of ``config`` started from a checkpoint that may lack some of its heads.

    With the checkpoint's architecture equal to ``config``'s this is :func:`load_detector`.
    Otherwise the backbone (arch, width, modality) must agree; every parameter and
    BatchNorm statistic the two share (same path and shape) comes from the checkpoint, the
    rest (e.g. the limb head of ``model.limb_fields`` on an export without it) keeps its
    initialisation, and the checkpoint's heads that ``config`` lacks are dropped. The model
    takes the checkpoint's score calibration, as :func:`load_detector` does.

    Args:
      config: the detector config to build.
      checkpoint_dir: anything :func:`load_detector` reads.

    Returns:
      (model in eval mode, new terms): the sorted top-level names of the modules that did
      not come from the checkpoint (empty when the architectures agree).

    Raises:
      ArchitectureMismatch: the backbones differ.
    """
    stored_model, stored = load_detector(checkpoint_dir)
    a, b = architecture_of(stored), architecture_of(config)
    if a == b:
        return load_detector(checkpoint_dir, config)[0], []
    backbone = {k: (a[k], b[k]) for k in a if k not in HEAD_KEYS and a[k] != b[k]}
    if backbone:
        check_architecture(stored, config, f"detector checkpoint {checkpoint_dir}")
    cfg = config_to_dict(config)
    cfg["model"]["calibration"] = list(stored_model.calibration)
    model = create_detector(cfg)
    flat_state = lambda m: dict(nnx.to_flat_state(nnx.state(m)))
    have, want = flat_state(stored_model), flat_state(model)
    new, flat = set(), []
    for path, var in want.items():
        old = have.get(path)
        if old is not None and old.shape == var.shape:
            var = var.replace(old.get_value())
        else:
            new.add(str(path[0]))
        flat.append((path, var))
    dropped = sorted({str(p[0]) for p in have} - {str(p[0]) for p in want})
    nnx.update(model, nnx.from_flat_state(flat))
    if dropped:
        logging.info("warm start from %s: dropped terms %s", checkpoint_dir, dropped)
    model.eval()
    return model, sorted(new)
