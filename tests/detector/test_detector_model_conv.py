"""The detector built of its fast layers against the same model built of the plain ``lax``
convolution and ``nnx.max_pool``: scores of the shipped models and training gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvpose_jax.detector import model as M


def _nnx_pool(x, k, s, p):
    from flax import nnx

    return nnx.max_pool(x, (k, k), strides=(s, s), padding=((p, p), (p, p)))


def _plain_layers_twin(model):
    """The same model with ``lax.conv_general_dilated`` convolutions and ``nnx.max_pool``."""
    from flax import nnx

    twin = nnx.merge(*nnx.split(model))
    for _, m in nnx.iter_graph(twin):
        if isinstance(m, nnx.Conv):
            m.conv_general_dilated = jax.lax.conv_general_dilated
    return twin


@pytest.mark.parametrize("modality", ["rgbd", "rgb", "depth"])
def test_shipped_detectors_same_scores_as_plain_layers(modality, monkeypatch):
    from mvpose_jax.detector import load_shipped_detector, predict_scores, prepare_inputs

    model, _ = load_shipped_detector(modality)
    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (2, 60, 84, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (2, 60, 84), dtype=np.uint16)
    x = prepare_inputs(color, depth, modality, 1.0)
    got = np.asarray(predict_scores(model, x))
    twin = _plain_layers_twin(model)
    monkeypatch.setattr(M, "max_pool", _nnx_pool)
    want = np.asarray(predict_scores(twin, x))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


@pytest.mark.parametrize("seed", [0])
def test_training_gradients_same_as_plain_layers(seed, monkeypatch):
    from flax import nnx

    from mvpose_jax.detector import create_detector

    # width 48 gives layer-4 convolutions of 384 x 384 channels (GEMM kernel gradients)
    model = create_detector(
        {"model": {"arch": "tiny", "width": 48, "locref": True}, "modality": "rgbd"}, seed=seed
    )
    model.train()
    x = jnp.asarray(np.random.default_rng(seed).normal(size=(2, 37, 45, 4)), jnp.float32)

    def grads(m):
        graphdef, params, rest = nnx.split(m, nnx.Param, ...)

        def loss(p):
            out = nnx.merge(graphdef, p, rest, copy=True)(x)
            return jnp.sum(jnp.sin(out["logits"])) + jnp.sum(out["locref"] ** 2)

        return jax.jit(jax.value_and_grad(loss))(params)

    value, g = grads(model)
    twin = _plain_layers_twin(model)
    monkeypatch.setattr(M, "max_pool", _nnx_pool)
    value_w, g_w = grads(twin)
    np.testing.assert_allclose(float(value), float(value_w), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_w)):
        scale = float(jnp.abs(b).max()) + 1e-12
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-4 * scale)
