"""Import of torchvision-style ResNet state dicts (.npz without torch, .pth with torch)."""

import numpy as np
import pytest
from flax import nnx

from mvpose_jax.detector.model import ARCHITECTURES, ResNetDetector, host_initialize
from mvpose_jax.detector.torch_import import load_torchvision_weights, read_state_dict


def torchvision_state_dict(stage_sizes, block, width=64, seed=0, num_classes=1000):
    """A random state dict with torchvision's ResNet keys and shapes, built with NumPy."""
    rng = np.random.default_rng(seed)
    sd = {}

    def conv(name, cout, cin, k):
        sd[f"{name}.weight"] = rng.normal(0, 0.1, (cout, cin, k, k)).astype(np.float32)

    def bn(name, c):
        sd[f"{name}.weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
        sd[f"{name}.bias"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{name}.running_mean"] = rng.normal(0, 0.1, c).astype(np.float32)
        sd[f"{name}.running_var"] = rng.uniform(0.5, 2, c).astype(np.float32)
        sd[f"{name}.num_batches_tracked"] = np.array(7, np.int64)

    conv("conv1", width, 3, 7)
    bn("bn1", width)
    exp = 1 if block == "basic" else 4
    cin = width
    for k, n in enumerate(stage_sizes):
        planes = width * 2**k
        for i in range(n):
            p = f"layer{k + 1}.{i}"
            if block == "basic":
                conv(f"{p}.conv1", planes, cin, 3)
                bn(f"{p}.bn1", planes)
                conv(f"{p}.conv2", planes, planes, 3)
                bn(f"{p}.bn2", planes)
            else:
                conv(f"{p}.conv1", planes, cin, 1)
                bn(f"{p}.bn1", planes)
                conv(f"{p}.conv2", planes, planes, 3)
                bn(f"{p}.bn2", planes)
                conv(f"{p}.conv3", planes * 4, planes, 1)
                bn(f"{p}.bn3", planes * 4)
            if i == 0 and (k > 0 or cin != planes * exp):
                conv(f"{p}.downsample.0", planes * exp, cin, 1)
                bn(f"{p}.downsample.1", planes * exp)
            cin = planes * exp
    sd["fc.weight"] = rng.normal(0, 0.01, (num_classes, cin)).astype(np.float32)
    sd["fc.bias"] = np.zeros(num_classes, np.float32)
    return sd


def _model(in_channels, stages=(1, 1, 1, 1), block="basic"):
    return nnx.eval_shape(
        lambda: ResNetDetector(stages, block, in_channels=in_channels, width=64, rngs=nnx.Rngs(0))
    )


def _check_against(model, sd, in_channels):
    rgb = sd["conv1.weight"]  # (O, 3, 7, 7)
    k = np.asarray(model.stem_conv.kernel[...])  # (7, 7, C, O)
    assert k.shape == (7, 7, in_channels, 64)
    mean = rgb.mean(1)
    if in_channels >= 3:
        np.testing.assert_array_equal(k[:, :, :3], np.transpose(rgb, (2, 3, 1, 0)))
    if in_channels != 3:
        np.testing.assert_allclose(k[:, :, -1], np.transpose(mean, (1, 2, 0)), rtol=1e-6)
    blk = model.stages[1][0]
    np.testing.assert_array_equal(
        np.asarray(blk.conv2.kernel[...]), np.transpose(sd["layer2.0.conv2.weight"], (2, 3, 1, 0))
    )
    np.testing.assert_array_equal(
        np.asarray(blk.downsample_bn.var[...]), sd["layer2.0.downsample.1.running_var"]
    )
    np.testing.assert_array_equal(np.asarray(model.stem_bn.scale[...]), sd["bn1.weight"])


@pytest.mark.parametrize("in_channels", [4, 3, 1])
def test_npz_import_without_torch(tmp_path, in_channels):
    sd = torchvision_state_dict((1, 1, 1, 1), "basic", seed=in_channels)
    path = tmp_path / "resnet.npz"
    np.savez(path, **sd)
    model = load_torchvision_weights(_model(in_channels), path)
    _check_against(model, sd, in_channels)


def test_bottleneck_import_and_errors(tmp_path):
    sd = torchvision_state_dict((1, 1, 1, 1), "bottleneck", seed=3)
    model = load_torchvision_weights(_model(4, block="bottleneck"), sd)
    _check_against(model, sd, 4)
    np.testing.assert_array_equal(
        np.asarray(model.stages[3][0].conv3.kernel[...]),
        np.transpose(sd["layer4.0.conv3.weight"], (2, 3, 1, 0)),
    )
    with pytest.raises(ValueError, match=r"layer1.0.conv1.weight has shape \(64, 64, 1, 1\)"):
        load_torchvision_weights(_model(4, block="basic"), sd)
    deeper = torchvision_state_dict((2, 1, 1, 1), "basic")
    with pytest.raises(ValueError, match="no block in this model"):
        load_torchvision_weights(_model(4), deeper)
    partial = {
        k: v
        for k, v in torchvision_state_dict((1, 1, 1, 1), "basic").items()
        if not k.startswith("layer4")
    }
    with pytest.raises(ValueError, match="unset"):
        load_torchvision_weights(_model(4), partial)
    narrow = nnx.eval_shape(
        lambda: ResNetDetector((1, 1, 1, 1), "basic", width=32, rngs=nnx.Rngs(0))
    )
    with pytest.raises(ValueError, match="conv1.weight has shape"):
        load_torchvision_weights(narrow, torchvision_state_dict((1, 1, 1, 1), "basic"))
    (tmp_path / "x.bin").write_bytes(b"")
    with pytest.raises(ValueError, match="must end in"):
        read_state_dict(tmp_path / "x.bin")
    with pytest.raises(ValueError, match="does not exist"):
        read_state_dict(tmp_path / "missing.npz")


def test_pth_import_matches_torch_forward(tmp_path):
    torch = pytest.importorskip("torch")
    from mvpose_jax.detector.torch_reference import copy_head, torch_detector

    stages, block = ARCHITECTURES["tiny"]
    tmodel = torch_detector("tiny", in_channels=3, width=64)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in tmodel.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.3, 0.3, generator=gen)
                m.running_var.uniform_(0.5, 2.0, generator=gen)
                m.weight.uniform_(0.5, 1.5, generator=gen)
                m.bias.uniform_(-0.2, 0.2, generator=gen)
    tmodel.eval()
    sd = {k: v for k, v in tmodel.state_dict().items() if not k.startswith("head.")}
    torch.save(sd, tmp_path / "r.pth")
    model = host_initialize(
        nnx.eval_shape(
            lambda: ResNetDetector(stages, block, in_channels=3, width=64, rngs=nnx.Rngs(0))
        ),
        0,
        block,
        -4.0,
    )
    load_torchvision_weights(model, tmp_path / "r.pth")
    model.eval()
    copy_head(tmodel, model)
    x = np.random.default_rng(0).normal(size=(2, 64, 72, 3)).astype(np.float32)
    want = tmodel(torch.from_numpy(x.transpose(0, 3, 1, 2))).detach().numpy().transpose(0, 2, 3, 1)
    got = np.asarray(nnx.jit(lambda m, x: m(x)["logits"])(model, x))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
