"""The strided backbone with its top-down decoder (``model.backbone_stride`` 16 / 32)."""

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import nnx

from mvpose_jax.detector import (
    create_detector,
    load_detector,
    predict_outputs,
    shipped_detector_path,
    warm_start_detector,
)
from mvpose_jax.detector.checkpoint import architecture_of, check_architecture
from mvpose_jax.detector.model import BACKBONE_STRIDES, ResNetDetector
from mvpose_jax.skeleton import NUM_JOINTS


def _cfg(stride, width=8, decoder=16):
    return {
        "model": {
            "arch": "tiny",
            "width": width,
            "locref": False,
            "backbone_stride": stride,
            "decoder_width": decoder,
        },
        "modality": "rgbd",
    }


@pytest.mark.parametrize("stride", sorted(BACKBONE_STRIDES))
@pytest.mark.parametrize("hw", [(64, 64), (57, 70), (161, 157)])
def test_every_backbone_stride_gives_stride8_maps(stride, hw):
    out = nnx.eval_shape(lambda: create_detector(_cfg(stride))(jnp.zeros((2, *hw, 4))))
    assert out["logits"].shape == (2, -(-hw[0] // 8), -(-hw[1] // 8), NUM_JOINTS)


def test_stage_resolutions_and_decoder_inputs():
    x = jnp.zeros((1, 96, 128, 4))
    for stride, inputs in ((16, (1, 3)), (32, (1, 2, 3))):
        model = nnx.eval_shape(lambda s=stride: create_detector(_cfg(s)))
        assert model.decoder_inputs == inputs
        assert model.feature_channels == 16
        outs = nnx.eval_shape(lambda s=stride: create_detector(_cfg(s)).stage_outputs(x))
        heights = [o.shape[1] for o in outs]
        assert heights[-1] == 96 // stride
        # each input of the decoder is twice as coarse as the one before
        assert [heights[k] for k in inputs] == [96 // 8 // 2**i for i in range(len(inputs))]
    assert create_detector(_cfg(8)).decoder is None


def test_dilated_default_is_unchanged_by_the_new_keys():
    # A config without the keys builds the stride-8 dilated model, weight for weight.
    plain = {"model": {"arch": "tiny", "width": 8, "locref": False}, "modality": "rgbd"}
    a = dict(nnx.to_flat_state(nnx.state(create_detector(plain))))
    b = dict(nnx.to_flat_state(nnx.state(create_detector(_cfg(8)))))
    assert a.keys() == b.keys()
    for path, var in a.items():
        np.testing.assert_array_equal(np.asarray(var.get_value()), np.asarray(b[path].get_value()))
    stored = {"model": {"arch": "tiny", "width": 8}, "data": {"modality": "rgbd"}}
    new = {"model": {**_cfg(8, decoder=99)["model"]}, "data": {"modality": "rgbd"}}
    check_architecture(stored, new, "old export")  # decoder width shapes nothing at 8
    assert architecture_of(stored)["model.backbone_stride"] == 8


def test_bad_backbone_stride():
    with pytest.raises(ValueError, match="backbone_stride must be one of"):
        ResNetDetector((1, 1, 1, 1), in_channels=4, width=8, backbone_stride=4, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="decoder_width must be >= 1"):
        ResNetDetector(
            (1, 1, 1, 1),
            in_channels=4,
            width=8,
            backbone_stride=16,
            decoder_width=0,
            rngs=nnx.Rngs(0),
        )


def test_warm_start_of_a_strided_model_from_the_dilated_export():
    path = shipped_detector_path("rgb")  # shipped dilated (stride 8)
    shipped, stored = load_detector(path)
    assert shipped.decoder is None
    cfg = ml_collections.ConfigDict(stored.to_dict())
    cfg.model.backbone_stride = 16
    cfg.model.decoder_width = 32
    model, new = warm_start_detector(cfg, path)
    # The stages keep their weights; the decoder and the heads (which now read the
    # decoder's channels) start from their initialisation.
    assert "decoder" in new and "head" in new and "stem_conv" not in new
    assert "stages" not in new
    np.testing.assert_array_equal(
        np.asarray(model.stages[3][0].conv1.kernel.get_value()),
        np.asarray(shipped.stages[3][0].conv1.kernel.get_value()),
    )
    images = np.random.default_rng(0).normal(size=(1, 48, 64, 3)).astype(np.float32)
    out = predict_outputs(model, images)
    assert out["scores"].shape == (1, NUM_JOINTS, 6, 8)
    with pytest.raises(ValueError, match="another architecture"):
        load_detector(path, cfg)
