"""The ResNet part detector in Flax NNX: a stride-8 backbone (dilated, or strided with a
top-down decoder back to stride 8) and a sigmoid part head."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.detector.layers import max_pool, nnx_conv_general_dilated
from mvpose_jax.skeleton import NUM_JOINTS, TREE_EDGES

#: limb fields of the optional head: one per inference-tree edge, in TREE_EDGES order.
NUM_LIMBS = len(TREE_EDGES)

OUTPUT_STRIDE = 8
#: backbone output stride -> (stage strides (first block), stage dilations). At 8 the last
#: two stages are dilated and the heads read the last stage; at 16 and 32 the stages are
#: strided and a top-down decoder brings the features back to stride 8 (:class:`Decoder`).
BACKBONE_STRIDES = {
    8: ((1, 2, 1, 1), (1, 1, 2, 4)),
    16: ((1, 2, 2, 1), (1, 1, 1, 2)),
    32: ((1, 2, 2, 2), (1, 1, 1, 1)),
}


def _conv(cin, cout, k, stride=1, dilation=1, *, rngs):
    pad = dilation * (k - 1) // 2
    return nnx.Conv(
        cin,
        cout,
        (k, k),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        kernel_dilation=(dilation, dilation),
        use_bias=False,
        kernel_init=nnx.initializers.variance_scaling(2.0, "fan_out", "normal"),
        conv_general_dilated=nnx_conv_general_dilated,
        rngs=rngs,
    )


def _head(cin, cout, bias_init, *, rngs):
    """A 1x1 output convolution with a bias (kernel drawn from N(0, 0.01^2))."""
    return nnx.Conv(
        cin,
        cout,
        (1, 1),
        padding=((0, 0), (0, 0)),
        conv_general_dilated=nnx_conv_general_dilated,
        kernel_init=nnx.initializers.normal(0.01),
        bias_init=bias_init,
        rngs=rngs,
    )


def _bn(c, *, rngs, zero_init=False):
    return nnx.BatchNorm(
        c,
        momentum=0.9,
        epsilon=1e-5,
        rngs=rngs,
        scale_init=nnx.initializers.zeros if zero_init else nnx.initializers.ones,
    )


def _set_shortcut(block: nnx.Module, cin: int, cout: int, stride: int, rngs: nnx.Rngs) -> None:
    """Gives a residual block its projection shortcut (1x1 convolution and BatchNorm), or
    none when the block keeps the shape of its input."""
    project = stride != 1 or cin != cout
    block.downsample_conv = nnx.data(_conv(cin, cout, 1, stride, rngs=rngs) if project else None)
    block.downsample_bn = nnx.data(_bn(cout, rngs=rngs) if project else None)


def _shortcut(block: nnx.Module, x: jax.Array) -> jax.Array:
    if block.downsample_conv is None:
        return x
    return block.downsample_bn(block.downsample_conv(x))


class BasicBlock(nnx.Module):
    """Two 3x3 convolutions with a residual connection (ResNet-18/34)."""

    expansion = 1

    def __init__(
        self,
        cin: int,
        planes: int,
        stride: int = 1,
        first_dilation: int = 1,
        dilation: int = 1,
        *,
        rngs: nnx.Rngs,
    ):
        self.conv1 = _conv(cin, planes, 3, stride, first_dilation, rngs=rngs)
        self.bn1 = _bn(planes, rngs=rngs)
        self.conv2 = _conv(planes, planes, 3, 1, dilation, rngs=rngs)
        self.bn2 = _bn(planes, rngs=rngs, zero_init=True)
        _set_shortcut(self, cin, planes, stride, rngs)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return jax.nn.relu(_shortcut(self, x) + y)


class Bottleneck(nnx.Module):
    """1x1 - 3x3 - 1x1 bottleneck with a residual connection (ResNet-50/101)."""

    expansion = 4

    def __init__(
        self,
        cin: int,
        planes: int,
        stride: int = 1,
        first_dilation: int = 1,
        dilation: int = 1,
        *,
        rngs: nnx.Rngs,
    ):
        del dilation  # a bottleneck has a single 3x3 convolution
        cout = planes * self.expansion
        self.conv1 = _conv(cin, planes, 1, rngs=rngs)
        self.bn1 = _bn(planes, rngs=rngs)
        self.conv2 = _conv(planes, planes, 3, stride, first_dilation, rngs=rngs)
        self.bn2 = _bn(planes, rngs=rngs)
        self.conv3 = _conv(planes, cout, 1, rngs=rngs)
        self.bn3 = _bn(cout, rngs=rngs, zero_init=True)
        _set_shortcut(self, cin, cout, stride, rngs)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = jax.nn.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return jax.nn.relu(_shortcut(self, x) + y)


_BLOCKS = {"basic": BasicBlock, "bottleneck": Bottleneck}


def _upsample2(x: jax.Array, like: jax.Array) -> jax.Array:
    """Nearest-neighbour x2 upsampling of (B, h, w, C), cropped to ``like``'s (h, w)."""
    y = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return y[:, : like.shape[1], : like.shape[2]]


class Decoder(nnx.Module):
    """Top-down path from a strided backbone's stages back to stride 8.

    It reads one stage per stride from 8 up (the last at each), each a stride 2 coarser
    than the one before. A 1x1 lateral convolution takes each to ``width`` channels; from
    the coarsest, each level is upsampled x2 (nearest) and added to the next finer lateral;
    a 3x3 convolution, BatchNorm and ReLU finish at stride 8.

    Args:
      channels: output channels of the stages it reads, finest (stride 8) first.
      width: channels of the path and of its output.
    """

    def __init__(self, channels: Sequence[int], width: int, *, rngs: nnx.Rngs):
        self.laterals = nnx.List([_conv(c, width, 1, rngs=rngs) for c in channels])
        self.smooth_conv = _conv(width, width, 3, rngs=rngs)
        self.smooth_bn = _bn(width, rngs=rngs)

    def __call__(self, feats: Sequence[jax.Array]) -> jax.Array:
        y = self.laterals[-1](feats[-1])
        for lateral, f in zip(self.laterals[-2::-1], feats[-2::-1]):
            y = _upsample2(y, f) + lateral(f)
        return jax.nn.relu(self.smooth_bn(self.smooth_conv(y)))


class ResNetDetector(nnx.Module):
    """ResNet backbone at output stride 8 with a sigmoid part head.

    Args:
      stage_sizes: number of blocks in each of the 4 stages.
      block: "basic" or "bottleneck".
      in_channels: 1 (depth), 3 (RGB) or 4 (RGB-D).
      width: channels of the stem and the first stage (64 is the standard ResNet); stage k has
        ``width * 2**k`` planes.
      num_joints: number of part score maps.
      backbone_stride: output stride of the backbone, a key of :data:`BACKBONE_STRIDES`: 8
        (dilated last stages, the heads read the last stage) or 16 / 32 (strided stages and
        a :class:`Decoder` of ``decoder_width`` channels back to stride 8; at width 16 and
        240 x 320 inputs, 16 runs 1.35x and trains 1.86x faster than 8 on a 2-core CPU,
        ``benchmarks/bench_detector_stride.py``).
      decoder_width: channels of the decoder (``backbone_stride`` > 8 only).
      locref: add the location-refinement head (two offsets per joint and cell).
      limb_fields: add the limb head: a part affinity field per edge of
        :data:`mvpose_jax.skeleton.TREE_EDGES` (2 channels, the unit vector parent -> child
        on the limb, zero elsewhere), linear outputs.
      head_bias_init: initial logit of the part head (a low prior keeps early training
        stable when positives are rare).
      calibration: (slope, offset) of the logit map fitted after training
        (:func:`mvpose_jax.detector.calibration.fit_calibration`): :func:`forward_logits`
        returns ``slope * logit + offset``, so the scores are calibrated probabilities. The
        training loss reads the raw ``"logits"``.
      rngs: parameter initialisation randomness.

    Calling the module on ``x`` of shape (B, H, W, in_channels) float32 (normalised as in
    :func:`mvpose_jax.detector.inputs.prepare_inputs`) returns a dict with ``"logits"``
    (B, ceil(H/8), ceil(W/8), J) and, when ``locref``, ``"locref"`` (B, h, w, J, 2) offsets
    in units of :data:`mvpose_jax.detector.targets.LOCREF_STDEV` pixels, and, when
    ``limb_fields``, ``"limb"`` (B, h, w, E, 2) fields (E = :data:`NUM_LIMBS`, last axis
    (x, y) in network-input pixel directions).
    """

    def __init__(
        self,
        stage_sizes: Sequence[int],
        block: str = "basic",
        *,
        in_channels: int = 4,
        width: int = 64,
        num_joints: int = NUM_JOINTS,
        backbone_stride: int = OUTPUT_STRIDE,
        decoder_width: int = 64,
        locref: bool = False,
        limb_fields: bool = False,
        head_bias_init: float = -4.0,
        calibration: tuple[float, float] = (1.0, 0.0),
        rngs: nnx.Rngs,
    ):
        if block not in _BLOCKS:
            raise ValueError(
                f"ResNetDetector: block must be one of {sorted(_BLOCKS)}, got {block!r}"
            )
        if in_channels not in (1, 3, 4):
            raise ValueError(f"ResNetDetector: in_channels must be 1, 3 or 4, got {in_channels}")
        if len(stage_sizes) != 4 or min(stage_sizes) < 1:
            raise ValueError(
                f"ResNetDetector: stage_sizes must be 4 positive ints, got {stage_sizes}"
            )
        if width < 1:
            raise ValueError(f"ResNetDetector: width must be >= 1, got {width}")
        if backbone_stride not in BACKBONE_STRIDES:
            raise ValueError(
                f"ResNetDetector: backbone_stride must be one of {sorted(BACKBONE_STRIDES)}, "
                f"got {backbone_stride}"
            )
        if backbone_stride > OUTPUT_STRIDE and decoder_width < 1:
            raise ValueError(f"ResNetDetector: decoder_width must be >= 1, got {decoder_width}")
        calibration = tuple(float(c) for c in calibration)
        if len(calibration) != 2 or not np.all(np.isfinite(calibration)) or calibration[0] <= 0:
            raise ValueError(
                f"ResNetDetector: calibration must be (slope > 0, offset), got {calibration}"
            )
        self.in_channels = in_channels
        self.num_joints = num_joints
        self.calibration = calibration
        block_cls = _BLOCKS[block]
        self.stem_conv = _conv(in_channels, width, 7, 2, rngs=rngs)
        self.stem_bn = _bn(width, rngs=rngs)
        stages, stage_channels = [], []
        cin = width
        prev_dilation = 1
        for k, (n, stride, dilation) in enumerate(
            zip(stage_sizes, *BACKBONE_STRIDES[backbone_stride])
        ):
            planes = width * 2**k
            blocks = []
            for i in range(n):
                blocks.append(
                    block_cls(
                        cin,
                        planes,
                        stride if i == 0 else 1,
                        prev_dilation if i == 0 else dilation,
                        dilation,
                        rngs=rngs,
                    )
                )
                cin = planes * block_cls.expansion
            prev_dilation = dilation
            stages.append(nnx.List(blocks))
            stage_channels.append(cin)
        self.stages = nnx.List(stages)
        self.backbone_stride = backbone_stride
        # The stem is at stride 4; the decoder reads the last stage at each stride >= 8.
        strides = 4 * np.cumprod(BACKBONE_STRIDES[backbone_stride][0])
        self.decoder_inputs = tuple(
            int(k)
            for k in range(len(strides))
            if strides[k] >= OUTPUT_STRIDE
            and (k == len(strides) - 1 or strides[k + 1] != strides[k])
        )
        self.decoder = nnx.data(
            Decoder([stage_channels[k] for k in self.decoder_inputs], decoder_width, rngs=rngs)
            if backbone_stride > OUTPUT_STRIDE
            else None
        )
        if self.decoder is not None:
            cin = decoder_width
        self.feature_channels = cin
        self.head = _head(cin, num_joints, nnx.initializers.constant(head_bias_init), rngs=rngs)
        self.locref_head = nnx.data(
            _head(cin, 2 * num_joints, nnx.initializers.zeros, rngs=rngs) if locref else None
        )
        # Created after the other heads so that a model without it draws the same weights.
        self.limb_head = nnx.data(
            _head(cin, 2 * NUM_LIMBS, nnx.initializers.zeros, rngs=rngs) if limb_fields else None
        )

    def stage_outputs(self, x: jax.Array) -> list[jax.Array]:
        """(B, H, W, C) input -> the output of each of the 4 stages (NHWC)."""
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"ResNetDetector: expected input (B, H, W, {self.in_channels}), "
                f"got shape {tuple(x.shape)}"
            )
        x = jax.nn.relu(self.stem_bn(self.stem_conv(x)))
        x = max_pool(x, 3, 2, 1)
        feats = []
        for stage in self.stages:
            for blk in stage:
                x = blk(x)
            feats.append(x)
        return feats

    def features(self, x: jax.Array) -> jax.Array:
        """(B, H, W, C) input -> (B, ceil(H/8), ceil(W/8), feature_channels): the last stage,
        or the decoder's output over the stages from stride 8 on."""
        feats = self.stage_outputs(x)
        if self.decoder is None:
            return feats[-1]
        return self.decoder([feats[k] for k in self.decoder_inputs])

    def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
        f = self.features(x)
        out = {"logits": self.head(f)}
        if self.locref_head is not None:
            loc = self.locref_head(f)
            out["locref"] = loc.reshape(*loc.shape[:-1], self.num_joints, 2)
        if self.limb_head is not None:
            limb = self.limb_head(f)
            out["limb"] = limb.reshape(*limb.shape[:-1], NUM_LIMBS, 2)
        return out


#: the standard depths; all share :class:`ResNetDetector`.
ARCHITECTURES: dict[str, tuple[tuple[int, ...], str]] = {
    "resnet18": ((2, 2, 2, 2), "basic"),
    "resnet34": ((3, 4, 6, 3), "basic"),
    "resnet50": ((3, 4, 6, 3), "bottleneck"),
    "resnet101": ((3, 4, 23, 3), "bottleneck"),
    # one block per stage; used for testing only.
    "tiny": ((1, 1, 1, 1), "basic"),
}

ResNet18 = functools.partial(ResNetDetector, ARCHITECTURES["resnet18"][0], "basic")
ResNet34 = functools.partial(ResNetDetector, ARCHITECTURES["resnet34"][0], "basic")
ResNet50 = functools.partial(ResNetDetector, ARCHITECTURES["resnet50"][0], "bottleneck")
ResNet101 = functools.partial(ResNetDetector, ARCHITECTURES["resnet101"][0], "bottleneck")
ResNetTiny = functools.partial(ResNetDetector, ARCHITECTURES["tiny"][0], "basic")

MODALITY_CHANNELS = {"rgbd": 4, "rgb": 3, "depth": 1}


def create_detector(config, *, seed: int | None = None) -> ResNetDetector:
    """Builds the detector described by a config.

    Args:
      config: the full detector config (with ``model`` and ``data.modality``) or its
        ``model`` sub-dict plus a ``modality`` key. ``model`` has ``arch`` (a key of
        :data:`ARCHITECTURES`), ``width``, ``locref`` and optionally ``limb_fields``
        (default False), ``backbone_stride`` (default 8), ``decoder_width`` (default 64)
        and ``head_bias_init``.
      seed: parameter-initialisation seed (default ``config.seed`` or 0).

    Returns:
      A :class:`ResNetDetector` in training mode.
    """
    model_cfg = config["model"] if "model" in config else config
    modality = config["data"]["modality"] if "data" in config else config["modality"]
    if modality not in MODALITY_CHANNELS:
        raise ValueError(
            f"create_detector: modality must be one of {sorted(MODALITY_CHANNELS)}, "
            f"got {modality!r}"
        )
    arch = model_cfg["arch"]
    if arch not in ARCHITECTURES:
        raise ValueError(
            f"create_detector: arch must be one of {sorted(ARCHITECTURES)}, got {arch!r}"
        )
    if seed is None:
        seed = int(config.get("seed", 0))
    stages, block = ARCHITECTURES[arch]
    head_bias = float(model_cfg.get("head_bias_init", -4.0))
    calibration = tuple(model_cfg.get("calibration", (1.0, 0.0)) or (1.0, 0.0))
    abstract = nnx.eval_shape(
        lambda: ResNetDetector(
            stages,
            block,
            in_channels=MODALITY_CHANNELS[modality],
            width=int(model_cfg["width"]),
            backbone_stride=int(model_cfg.get("backbone_stride", OUTPUT_STRIDE)),
            decoder_width=int(model_cfg.get("decoder_width", 64)),
            locref=bool(model_cfg.get("locref", False)),
            limb_fields=bool(model_cfg.get("limb_fields", False)),
            head_bias_init=head_bias,
            calibration=calibration,
            rngs=nnx.Rngs(seed),
        )
    )
    return host_initialize(abstract, seed, block, head_bias)


def host_initialize(
    abstract: ResNetDetector, seed: int, block: str, head_bias_init: float
) -> ResNetDetector:
    """Fills an abstract detector (from ``nnx.eval_shape``) with initial weights on the host.

    The distributions are those of the module's own initialisers — He-normal (fan-out)
    convolution kernels, N(0, 0.01^2) head kernels, the head bias at ``head_bias_init``,
    BatchNorm as the identity except a zero scale on the last BatchNorm of every residual
    branch — but drawn with ``np.random.default_rng(seed)``, so building a model compiles no
    XLA program (eager initialisation compiles one random kernel per parameter shape, which
    dominates the start-up time of small runs on the CPU).
    """
    graphdef, state = nnx.split(abstract)
    main_rng = np.random.default_rng(seed)
    # The limb head draws from its own stream, so that adding it leaves every other initial
    # weight as it is without the head.
    limb_rng = np.random.default_rng([seed, 1])
    last_bn = "bn2" if block == "basic" else "bn3"

    def fill(path, var):
        names = [str(p) for p in path]
        shape, dtype = var.shape, var.dtype
        leaf, owner = names[-1], names[-2] if len(names) > 1 else ""
        is_head = names[0] in ("head", "locref_head", "limb_head")
        rng = limb_rng if names[0] == "limb_head" else main_rng
        if leaf == "kernel":
            if is_head:
                value = rng.normal(0.0, 0.01, shape)
            else:
                fan_out = shape[0] * shape[1] * shape[3]
                value = rng.normal(0.0, np.sqrt(2.0 / fan_out), shape)
        elif leaf == "bias" and names[0] == "head":
            value = np.full(shape, head_bias_init)
        elif leaf == "scale":
            value = np.zeros(shape) if owner == last_bn else np.ones(shape)
        elif leaf == "var":
            value = np.ones(shape)
        elif leaf in ("bias", "mean"):
            value = np.zeros(shape)
        else:
            raise ValueError(f"host_initialize: unexpected variable {'/'.join(names)}")
        return jnp.asarray(value, dtype)

    flat = [(path, var.replace(fill(path, var))) for path, var in nnx.to_flat_state(state)]
    return nnx.merge(graphdef, nnx.from_flat_state(flat))


def output_shape(height: int, width: int) -> tuple[int, int]:
    """Score-map size (h, w) = (ceil(H/8), ceil(W/8)) of an H x W network input."""
    return -(-int(height) // OUTPUT_STRIDE), -(-int(width) // OUTPUT_STRIDE)


def count_params(model: nnx.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def scores_from_logits(logits: jax.Array) -> jax.Array:
    """(B, h, w, J) logits -> (B, J, h, w) float32 sigmoid scores in [0, 1]."""
    return jnp.transpose(jax.nn.sigmoid(logits.astype(jnp.float32)), (0, 3, 1, 2))


def forward_logits(graphdef: nnx.GraphDef, states: Sequence, images: jax.Array) -> jax.Array:
    """Part logits (B, h, w, J) of the detector ``nnx.merge(graphdef, *states)`` on images.

    The functional form of calling the model, for use inside ``jax.jit`` with the graphdef
    static: ``states`` are what ``nnx.split`` returned beside the graphdef (e.g.
    ``(params, batch_stats)``), ``images`` (B, H, W, C) normalised network input. The logits
    carry the model's calibration (``slope * logit + offset``).
    """
    return forward_outputs(graphdef, states, images)["logits"]


def forward_outputs(graphdef: nnx.GraphDef, states: Sequence, images: jax.Array) -> dict:
    """:func:`forward_logits` with every head: ``"logits"`` (B, h, w, J), calibrated, and,
    when the model has the limb head, ``"limb_fields"`` (B, E, 2, h, w) float32 (edges of
    :data:`~mvpose_jax.skeleton.TREE_EDGES`, (x, y)), the layout that
    :func:`mvpose_jax.pictorial.detect` reads."""
    model = nnx.merge(graphdef, *states)
    slope, offset = model.calibration
    raw = model(images)
    logits = raw["logits"]
    if (slope, offset) != (1.0, 0.0):
        logits = logits * jnp.float32(slope) + jnp.float32(offset)
    out = {"logits": logits}
    if "limb" in raw:
        out["limb_fields"] = jnp.transpose(raw["limb"].astype(jnp.float32), (0, 3, 4, 1, 2))
    return out
