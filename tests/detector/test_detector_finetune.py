"""The paper's fine-tuning recipe (``configs/detector.py:finetune``) as the optimiser sees it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from configs.detector import get_config
from mvpose_jax.detector.state import abstract_train_state, make_optimizer


def _flat(tree):
    return {"/".join(map(str, k)): np.asarray(v) for k, v in nnx.to_flat_state(tree)}


def test_finetune_recipe_rates():
    """5e-5 for the stem and head, 5e-6 for the backbone, SGD with weight decay 1e-4."""
    c = get_config("finetune,smoke")
    assert (c.optim.name, c.optim.schedule) == ("sgd", "constant")
    assert (c.optim.lr, c.optim.backbone_lr_mult) == (5e-5, 0.1)
    rng = np.random.default_rng(0)
    params = jax.tree.map(
        lambda s: jnp.asarray(rng.normal(size=s.shape), s.dtype), abstract_train_state(c)["params"]
    )
    grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
    tx = make_optimizer(c)
    updates, _ = jax.jit(lambda g, p: tx.update(g, tx.init(p), p))(grads, params)
    up, g, p = _flat(updates), _flat(grads), _flat(params)
    wd = c.optim.weight_decay
    clip = c.optim.grad_clip
    norm = np.sqrt(sum(float(np.sum(np.square(v))) for v in g.values()))
    scale = min(1.0, clip / norm) if clip > 0 else 1.0
    checked = {"adapted": 0, "backbone": 0}
    for name in up:
        lr = 5e-5 if name.startswith(("stem", "head")) else 5e-6
        # First SGD step with momentum: the velocity is the (clipped) gradient plus decay.
        expect = -lr * (scale * g[name] + wd * p[name])
        np.testing.assert_allclose(up[name], expect, rtol=2e-4, atol=1e-12, err_msg=name)
        checked["adapted" if lr == 5e-5 else "backbone"] += 1
    assert checked["adapted"] >= 3 and checked["backbone"] >= 3
