"""The detector built of its fast layers against the same model built of the plain ``lax``
convolution and ``nnx.max_pool``: scores of the shipped models and training gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import EPS64, gamma

from mvpose_jax.detector import model as M


def _nnx_pool(x, k, s, p):
    from flax import nnx

    return nnx.max_pool(x, (k, k), strides=(s, s), padding=((p, p), (p, p)))


def _float64(model):
    """The model with float64 parameters and statistics (run it under ``jax.enable_x64``)."""
    from flax import nnx

    graphdef, state = nnx.split(model)
    as64 = lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return nnx.merge(graphdef, jax.tree.map(as64, state))


# Whole networks are compared in float64: their ReLUs and max-pools make the gradient jump
# where a pre-activation crosses 0 or two window values swap order, and float32 evaluations
# that differ by rounding land on different sides of such a kink (seed 0 of the gradient
# test has one within ~1e-6 relative of its float32 input: a 3.6e-2 relative jump of some
# gradients, on either implementation, depending on the CPU's rounding). In float64 the
# same code paths run and kinks are 1e10 times less likely to be crossed. Bound: every
# layer on the way adds at most gamma(n_l) of its inputs' magnitude, n_l its reduction size
# (k*k*C forward and backward, B*h*w for kernel gradients); _NET_TERMS over-counts their sum
# for these tiny networks, and _AMPLIFY allows for the growth of those errors through the
# later layers (BatchNorm's division by batch deviations, the loss). Measured: gradients
# within 5e-15 relative (the bound is 1.1e-9), the scores identical after the float32 cast.
_NET_TERMS = 100_000
_AMPLIFY = 100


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
    with jax.enable_x64(True):
        got = np.asarray(predict_scores(_float64(model), jnp.asarray(x, jnp.float64)))
        twin = _plain_layers_twin(_float64(model))
        monkeypatch.setattr(M, "max_pool", _nnx_pool)
        want = np.asarray(predict_scores(twin, jnp.asarray(x, jnp.float64)))
    # scores leave the network as float32 sigmoids in [0, 1]: one float32 rounding each
    tol = _AMPLIFY * gamma(_NET_TERMS, np.float64) + 2 * EPS64 + float(np.finfo(np.float32).eps)
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)


@pytest.mark.parametrize("seed", [0])
def test_training_gradients_same_as_plain_layers(seed, monkeypatch):
    from flax import nnx

    from mvpose_jax.detector import create_detector

    # width 48 gives layer-4 convolutions of 384 x 384 channels (GEMM kernel gradients)
    model = create_detector(
        {"model": {"arch": "tiny", "width": 48, "locref": True}, "modality": "rgbd"}, seed=seed
    )
    model.train()
    x = np.random.default_rng(seed).normal(size=(2, 37, 45, 4))

    def grads(m):
        graphdef, params, rest = nnx.split(m, nnx.Param, ...)

        def loss(p):
            out = nnx.merge(graphdef, p, rest, copy=True)(x)
            return jnp.sum(jnp.sin(out["logits"])) + jnp.sum(out["locref"] ** 2)

        return jax.jit(jax.value_and_grad(loss))(params)

    with jax.enable_x64(True):
        x = jnp.asarray(x, jnp.float64)
        value, g = grads(_float64(model))
        twin = _plain_layers_twin(_float64(model))
        monkeypatch.setattr(M, "max_pool", _nnx_pool)
        value_w, g_w = grads(twin)
    rel = _AMPLIFY * gamma(_NET_TERMS, np.float64)
    np.testing.assert_allclose(float(value), float(value_w), rtol=rel)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_w)):
        assert a.dtype == b.dtype == jnp.float64
        scale = float(np.abs(np.asarray(b)).max())
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=rel * scale)
