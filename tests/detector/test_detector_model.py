"""Shapes, strides, modalities, normalisation and the pixel <-> cell mapping of the detector."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvpose_jax.detector import (
    CELL_OFFSET,
    RGB_MEAN,
    RGB_STD,
    cell_to_pixel,
    create_detector,
    output_shape,
    pixel_to_cell,
    predict_scores,
    prepare_inputs,
)
from mvpose_jax.detector.model import (
    ARCHITECTURES,
    ResNet18,
    ResNet34,
    ResNet50,
    ResNet101,
    ResNetDetector,
    ResNetTiny,
    count_params,
)
from mvpose_jax.detector.targets import make_targets
from mvpose_jax.skeleton import NUM_JOINTS


def _cfg(arch="tiny", width=8, modality="rgbd", locref=False):
    return {"model": {"arch": arch, "width": width, "locref": locref}, "modality": modality}


def _abstract_forward(make, x_shape):
    """Output shapes of ``make()(zeros(x_shape))`` traced without computing (fast)."""
    return nnx.eval_shape(lambda: make()(jnp.zeros(x_shape)))


@pytest.fixture(scope="module")
def tiny_rgbd():
    model = create_detector(_cfg())
    model.eval()
    return model


def test_tiny_forward_is_finite(tiny_rgbd):
    x = np.random.default_rng(0).normal(size=(2, 64, 64, 4)).astype(np.float32)
    s = predict_scores(tiny_rgbd, x)
    assert s.shape == (2, NUM_JOINTS, 8, 8)
    assert np.all(np.isfinite(np.asarray(s)))


@pytest.mark.parametrize("modality,channels", [("rgbd", 4), ("rgb", 3), ("depth", 1)])
@pytest.mark.parametrize("hw", [(64, 64), (57, 70)])
def test_tiny_shapes_every_modality(modality, channels, hw):
    out = _abstract_forward(lambda: create_detector(_cfg(modality=modality)), (2, *hw, channels))
    assert out["logits"].shape == (2, -(-hw[0] // 8), -(-hw[1] // 8), NUM_JOINTS)
    assert output_shape(*hw) == out["logits"].shape[1:3]
    assert "locref" not in out


@pytest.mark.parametrize(
    "partial,arch",
    [
        (ResNet18, "resnet18"),
        (ResNet34, "resnet34"),
        (ResNet50, "resnet50"),
        (ResNet101, "resnet101"),
    ],
)
def test_every_depth_stride8_and_block_counts(partial, arch):
    model = nnx.eval_shape(lambda: partial(in_channels=4, width=4, rngs=nnx.Rngs(0)))
    stages, block = ARCHITECTURES[arch]
    assert [len(s) for s in model.stages] == list(stages)
    expansion = 1 if block == "basic" else 4
    assert model.feature_channels == 4 * 8 * expansion
    if arch in ("resnet18", "resnet50"):  # resnet34/101 only repeat blocks of these
        out = _abstract_forward(
            lambda: partial(in_channels=1, width=4, rngs=nnx.Rngs(0)), (1, 408, 544, 1)
        )
        assert out["logits"].shape == (1, 51, 68, NUM_JOINTS)


def test_full_width_resnet18_matches_torchvision_parameter_count():
    # torchvision resnet18 has 11,689,512 parameters, 513,000 of them in fc (512*1000+1000);
    # ours adds the 10-way 1x1 head (512*10+10) and has 4 stem input channels (+64*49).
    model = nnx.eval_shape(lambda: ResNet18(in_channels=3, width=64, rngs=nnx.Rngs(0)))
    assert count_params(model) == 11_689_512 - 513_000 + 5130


def test_locref_head_optional():
    out = _abstract_forward(lambda: create_detector(_cfg(locref=True)), (1, 64, 64, 4))
    assert out["locref"].shape == (1, 8, 8, NUM_JOINTS, 2)
    assert create_detector(_cfg()).locref_head is None


def test_initial_scores_are_the_head_prior(tiny_rgbd):
    s = predict_scores(tiny_rgbd, jnp.zeros((2, 64, 64, 4)))
    assert s.shape == (2, NUM_JOINTS, 8, 8)
    assert s.dtype == jnp.float32
    assert float(s.min()) >= 0 and float(s.max()) <= 1
    # normal(0.01) head on bounded features: scores close to sigmoid(-4)
    np.testing.assert_allclose(np.asarray(s), jax.nn.sigmoid(-4.0), atol=0.02)


def test_bad_inputs(tiny_rgbd):
    model = tiny_rgbd
    with pytest.raises(ValueError, match=r"expected input \(B, H, W, 4\)"):
        model(jnp.zeros((1, 64, 64, 3)))
    with pytest.raises(ValueError, match="expected images"):
        predict_scores(model, np.zeros((1, 64, 64, 1), np.float32))
    with pytest.raises(ValueError, match="one size"):
        predict_scores(
            model, [np.zeros((64, 64, 4), np.float32), np.zeros((32, 64, 4), np.float32)]
        )
    with pytest.raises(ValueError, match="uint8"):
        predict_scores(model, np.zeros((1, 64, 64, 4), np.uint8))
    with pytest.raises(ValueError, match="modality"):
        create_detector(_cfg(modality="thermal"))
    with pytest.raises(ValueError, match="arch"):
        create_detector(_cfg(arch="resnet7"))
    with pytest.raises(ValueError, match="in_channels"):
        ResNetTiny(in_channels=2, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="block"):
        ResNetDetector((1, 1, 1, 1), "wide", rngs=nnx.Rngs(0))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prepare_inputs_normalisation(seed):
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 256, (2, 16, 24, 3), dtype=np.uint8)
    depth = rng.integers(0, 6000, (2, 16, 24), dtype=np.uint16)
    depth[:, :3] = 0
    x = prepare_inputs(color, depth, "rgbd", 1.0)
    assert x.shape == (2, 16, 24, 4) and x.dtype == np.float32
    np.testing.assert_allclose(
        x[..., :3], (color / 255.0 - RGB_MEAN) / RGB_STD, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(x[..., 3], depth / 1000.0, rtol=1e-6)
    assert np.all(x[:, :3, :, 3] == 0)
    np.testing.assert_array_equal(prepare_inputs(color, None, "rgb"), x[..., :3])
    np.testing.assert_array_equal(prepare_inputs(None, depth, "depth"), x[..., 3:])


def test_color_table_is_the_formula_bit_for_bit():
    from mvpose_jax.detector.inputs import normalize_color

    v = np.arange(256, dtype=np.uint8)
    rgb = np.stack([v, v[::-1], np.roll(v, 77)], -1).reshape(16, 16, 3)  # every value, channel
    formula = ((rgb.astype(np.float32) / 255.0) - RGB_MEAN) / RGB_STD
    table = normalize_color(rgb)
    assert table.dtype == np.float32 and table.shape == rgb.shape
    np.testing.assert_array_equal(table, formula)
    np.testing.assert_array_equal(normalize_color(rgb[0, 0]), formula[0, 0])  # one pixel
    np.testing.assert_array_equal(normalize_color(rgb.astype(np.float32)), formula)


@pytest.mark.parametrize("scale", [1.0, 0.7, 0.5])
def test_prepare_inputs_colour_is_the_table_bit_for_bit(scale):
    # RGB-D input is written in one contiguous 4-channel pass; its colour channels must be
    # the look-up table's values of the resized image, exactly as the RGB-only input.
    import cv2

    from mvpose_jax.detector.inputs import normalize_color

    rng = np.random.default_rng(3)
    color = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    depth = rng.integers(0, 6000, (2, 30, 40), dtype=np.uint16)
    x = prepare_inputs(color, depth, "rgbd", scale)
    h, w = x.shape[1:3]
    for b in range(2):
        img = color[b]
        if (h, w) != (30, 40):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(x[b, ..., :3], normalize_color(img))
    np.testing.assert_array_equal(prepare_inputs(color, None, "rgb", scale), x[..., :3])
    np.testing.assert_array_equal(prepare_inputs(None, depth, "depth", scale), x[..., 3:])
    # other dtypes take the formula (float input resized by the same interpolation)
    xf = prepare_inputs(color.astype(np.float32), depth, "rgbd", scale)
    np.testing.assert_allclose(xf[..., :3], x[..., :3], atol=0.05 if scale != 1.0 else 1e-6)
    np.testing.assert_array_equal(xf[..., 3], x[..., 3])


def test_prepare_inputs_scale_keeps_missing_depth_exact():
    depth = np.zeros((1, 480, 640), np.uint16)
    depth[:, :, 320:] = 2500
    x = prepare_inputs(None, depth, "depth", 0.85)
    assert x.shape == (1, 408, 544, 1)
    assert set(np.unique(x).tolist()) == {0.0, np.float32(2.5)}  # nearest: no blending


def test_prepare_inputs_errors():
    c = np.zeros((16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="same size"):
        prepare_inputs([c, np.zeros((8, 16, 3), np.uint8)], None, "rgb")
    with pytest.raises(ValueError, match="needs depth"):
        prepare_inputs(c[None], None, "rgbd")
    with pytest.raises(ValueError, match="modality"):
        prepare_inputs(c[None], None, "ir")
    with pytest.raises(ValueError, match="differ"):
        prepare_inputs(c[None], np.zeros((1, 8, 8), np.uint16), "rgbd")
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        prepare_inputs(np.zeros((1, 16, 16, 4), np.uint8), None, "rgb")


@pytest.mark.parametrize("scale", [1.0, 0.85, 0.5])
def test_pixel_cell_roundtrip(scale):
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 600, (50, 2))
    np.testing.assert_allclose(cell_to_pixel(pixel_to_cell(uv, scale), scale), uv, atol=1e-9)
    cells = np.array([[0, 0], [3, 2]])
    np.testing.assert_allclose(cell_to_pixel(cells, 1.0), [[3.5, 3.5], [27.5, 19.5]])
    assert CELL_OFFSET == 3.5


@pytest.mark.parametrize("seed", range(4))
def test_target_centre_is_the_mapped_cell(seed):
    # a joint at network pixel p makes the cell nearest pixel_to_cell(p) positive, and the
    # positive cells are those whose mapped centres lie within the radius.
    rng = np.random.default_rng(seed)
    uv = rng.uniform(4, 60, 2)
    kp = np.zeros((1, NUM_JOINTS, 3), np.float32)
    kp[0, 0] = (*uv, 2)
    t, _ = make_targets(jnp.asarray(kp), (8, 8), radius=6.0)
    c, r = np.rint(pixel_to_cell(uv)).astype(int)
    assert t[r, c, 0] == 1
    rr, cc = np.nonzero(np.asarray(t[..., 0]))
    centres = cell_to_pixel(np.stack([cc, rr], -1))
    assert np.all(np.linalg.norm(centres - uv, axis=-1) <= 6.0)


def test_host_initialisation_matches_the_module_initialisers():
    fast = create_detector(_cfg(arch="resnet18", width=16, locref=True), seed=3)
    ref = nnx.eval_shape(lambda: ResNet18(in_channels=4, width=16, locref=True, rngs=nnx.Rngs(3)))
    a = dict(nnx.to_flat_state(nnx.state(fast)))
    b = dict(nnx.to_flat_state(nnx.state(ref)))
    assert a.keys() == b.keys()
    for path, var in a.items():
        name = "/".join(map(str, path))
        assert var.shape == b[path].shape and type(var) is type(b[path]), name
        v = np.asarray(var[...])
        if path[-1] == "kernel" and path[0] in ("head", "locref_head"):
            assert abs(v.std() - 0.01) < 0.002, name
        elif path[-1] == "kernel":
            fan_out = v.shape[0] * v.shape[1] * v.shape[3]
            assert abs(v.std() / np.sqrt(2 / fan_out) - 1) < 0.1, name
        elif path == ("head", "bias"):
            np.testing.assert_array_equal(v, -4.0)
        elif path[-1] == "scale":
            np.testing.assert_array_equal(v, 0.0 if path[-2] == "bn2" else 1.0)
    again = create_detector(_cfg(arch="resnet18", width=16, locref=True), seed=3)
    np.testing.assert_array_equal(
        np.asarray(again.stem_conv.kernel[...]), np.asarray(fast.stem_conv.kernel[...])
    )


@pytest.mark.parametrize("modality", ["rgbd", "rgb", "depth"])
def test_shipped_detectors_load_and_run(modality):
    from mvpose_jax.detector import load_shipped_detector, shipped_detector_path

    path = shipped_detector_path(modality)
    assert (path / "config.json").exists(), f"shipped detector missing at {path}"
    model, cfg = load_shipped_detector(modality)
    assert (
        cfg.data.modality == modality
        and model.in_channels == {"rgbd": 4, "rgb": 3, "depth": 1}[modality]
    )
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (1, 48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (1, 48, 64), dtype=np.uint16)
    s = predict_scores(model, prepare_inputs(color, depth, modality, 1.0))
    assert s.shape == (1, NUM_JOINTS, 6, 8)
    assert np.all((np.asarray(s) >= 0) & (np.asarray(s) <= 1))
    with pytest.raises(ValueError, match="modality"):
        shipped_detector_path("thermal")
