"""The detector's training state pytree and its optimiser (per-layer learning rates)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx

from mvpose_jax.detector.model import create_detector

__all__ = [
    "ADAPTED_PREFIXES",
    "abstract_model_state",
    "abstract_train_state",
    "config_to_dict",
    "init_train_state",
    "learning_rate_schedule",
    "make_optimizer",
    "param_labels",
]

#: top-level modules trained at ``optim.lr``; the rest at ``optim.lr * optim.backbone_lr_mult``.
ADAPTED_PREFIXES = ("stem_conv", "stem_bn", "decoder", "head", "locref_head", "limb_head")


def config_to_dict(config) -> dict:
    """A config (``ConfigDict`` or nested dict) as plain JSON-compatible dicts."""
    if isinstance(config, ml_collections.ConfigDict):
        return json.loads(config.to_json())
    return json.loads(json.dumps(config))


def _top_key(path) -> str:
    p = path[0]
    return str(getattr(p, "key", getattr(p, "name", p)))


def param_labels(params):
    """ "adapted" for the stem, the decoder and the heads, "backbone" for the residual
    stages (a pytree)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "adapted" if _top_key(path) in ADAPTED_PREFIXES else "backbone", params
    )


def learning_rate_schedule(optim, total_steps: int, base_lr: float):
    """The optax schedule ``optim.schedule`` ("constant" or "warmup_cosine") from ``base_lr``."""
    if optim.schedule == "constant":
        return optax.constant_schedule(base_lr)
    if optim.schedule == "warmup_cosine":
        warm = int(min(optim.warmup_steps, max(total_steps - 1, 0)))
        return optax.warmup_cosine_decay_schedule(
            0.0,
            base_lr,
            warmup_steps=max(warm, 1),
            decay_steps=max(total_steps, warm + 2),
            end_value=base_lr * optim.end_lr_fraction,
        )
    raise ValueError(
        f"optim.schedule must be 'constant' or 'warmup_cosine', got {optim.schedule!r}"
    )


def make_optimizer(config) -> optax.GradientTransformation:
    """The optax transformation for ``config.optim`` over ``config.train.steps`` steps.

    ``optax.multi_transform`` over :func:`param_labels`: the "adapted" layers (stem,
    decoder and heads) at ``optim.lr``, the backbone at ``optim.lr * optim.backbone_lr_mult``.
    """
    optim, steps = config.optim, int(config.train.steps)

    def one(lr_mult):
        sched = learning_rate_schedule(optim, steps, optim.lr * lr_mult)
        if optim.name == "adam":
            return optax.adamw(sched, weight_decay=optim.weight_decay)
        if optim.name == "sgd":
            return optax.chain(
                optax.add_decayed_weights(optim.weight_decay),
                optax.sgd(sched, momentum=optim.momentum),
            )
        raise ValueError(f"optim.name must be 'adam' or 'sgd', got {optim.name!r}")

    tx = optax.multi_transform(
        {"adapted": one(1.0), "backbone": one(optim.backbone_lr_mult)}, param_labels
    )
    if optim.grad_clip > 0:
        tx = optax.chain(optax.clip_by_global_norm(optim.grad_clip), tx)
    return tx


def init_train_state(config, model=None) -> tuple[nnx.GraphDef, dict]:
    """(graphdef in train mode, state pytree) of a fresh run (or of a given model).

    The state is ``{"params", "batch_stats", "opt_state", "step", "rng", "data"}``: ``rng``
    holds the raw data of the training key, ``data`` the data-order state
    ``{"epoch", "position"}``.
    """
    if model is None:
        model = create_detector(config)
    model.train()
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    tx = make_optimizer(config)
    state = {
        "params": params,
        "batch_stats": batch_stats,
        "opt_state": tx.init(params),
        "step": jnp.zeros((), jnp.int32),
        "rng": jax.random.key_data(jax.random.key(int(config.seed))),
        "data": {"epoch": jnp.zeros((), jnp.int32), "position": jnp.zeros((), jnp.int32)},
    }
    return graphdef, state


def abstract_model_state(config):
    """(graphdef, abstract params, abstract batch_stats) without allocating weights."""
    abstract = nnx.eval_shape(lambda: create_detector(config))
    return nnx.split(abstract, nnx.Param, nnx.BatchStat)


def abstract_train_state(config) -> dict:
    """The state pytree as ShapeDtypeStructs, built with ``nnx.eval_shape`` (no allocation)."""
    _, abs_params, abs_bs = abstract_model_state(config)
    tx = make_optimizer(config)
    sds = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype)
    return {
        "params": abs_params,
        "batch_stats": abs_bs,
        "opt_state": jax.eval_shape(tx.init, abs_params),
        "step": sds((), jnp.int32),
        "rng": jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0))),
        "data": {"epoch": sds((), jnp.int32), "position": sds((), jnp.int32)},
    }
