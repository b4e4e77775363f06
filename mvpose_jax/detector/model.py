"""The ResNet part detector in Flax NNX (DeeperCut-style, output stride 8).

Architecture: a ResNet backbone (BasicBlock for ResNet-18/34, Bottleneck for ResNet-50/101)
whose stem accepts 1 (depth), 3 (RGB) or 4 (RGB-D) input channels, with the strides of the
last two stages replaced by dilation (2 and 4), so the output stride is 8. A 1x1 part head
gives one logit per joint per cell (a sigmoid gives the part score); an optional
location-refinement head gives a (du, dv) offset per joint per cell (off by default; the
paper found it did not help).

Layout is NHWC throughout. Paddings are those of torchvision's ResNet (7x7/2 pad 3, 3x3
max-pool/2 pad 1, 3x3 pad = dilation), so weights imported from a torchvision state dict
compute the same function, and an input of H x W gives ``ceil(H/8) x ceil(W/8)`` cells.

Evaluation on the CPU: every convolution goes through :func:`conv2d` and the max pooling
through :func:`max_pool`, which compute the functions (and gradients) of
``lax.conv_general_dilated`` and ``nnx.max_pool`` in forms that XLA:CPU runs faster (the
stem on space-to-depth blocks, kernel gradients of the wide and of the 1 x 1 convolutions
as per-tap GEMMs, the pooling gradient as masked strided copies); parameters and outputs
are those of the plain layers.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mvpose_jax.skeleton import NUM_JOINTS

OUTPUT_STRIDE = 8
#: stage strides (first block) and dilations of a stride-8 backbone.
_STAGE_STRIDES = (1, 2, 1, 1)
_STAGE_DILATIONS = (1, 1, 2, 4)


_DIMENSION_NUMBERS = ("NHWC", "HWIO", "NHWC")


def _lax_conv(x, kernel, stride, padding, dilation):
    return jax.lax.conv_general_dilated(
        x,
        kernel,
        (stride, stride),
        ((padding, padding),) * 2,
        rhs_dilation=(dilation, dilation),
        dimension_numbers=_DIMENSION_NUMBERS,
    )


def _space_to_depth_conv(x, kernel, stride, padding):
    """A strided k x k convolution as a stride-1 convolution on space-to-depth blocks.

    With ``kq = ceil(k / s)``, the kernel is zero-padded to ``kq * s`` and both the padded
    input and the kernel are cut into s x s blocks stacked along the channels, so the result
    is a ``kq x kq`` stride-1 VALID convolution over ``s * s * C`` channels: the same sums of
    products (plus products with the zero taps), which XLA:CPU evaluates several times faster
    than a strided convolution with few input channels (the RGB-D stem), forward and for the
    kernel gradient.
    """
    b, h, w, c = x.shape
    k, s, p = kernel.shape[0], stride, padding
    cout = kernel.shape[-1]
    ho, wo = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    kq = -(-k // s)
    hs, ws = s * (ho + kq - 1), s * (wo + kq - 1)
    # rows/columns past hs/ws feed no output; pad (or crop) the input to exactly hs x ws.
    xp = jnp.pad(x, ((0, 0), (p, max(hs - h - p, 0)), (p, max(ws - w - p, 0)), (0, 0)))
    xp = xp[:, :hs, :ws]
    xs = xp.reshape(b, hs // s, s, ws // s, s, c).transpose(0, 1, 3, 2, 4, 5)
    xs = xs.reshape(b, hs // s, ws // s, s * s * c)
    kp = jnp.pad(kernel, ((0, kq * s - k), (0, kq * s - k), (0, 0), (0, 0)))
    ks = kp.reshape(kq, s, kq, s, c, cout).transpose(0, 2, 1, 3, 4, 5)
    ks = ks.reshape(kq, kq, s * s * c, cout)
    return jax.lax.conv_general_dilated(
        xs, ks, (1, 1), "VALID", dimension_numbers=_DIMENSION_NUMBERS
    )


def _kernel_grad(x, g, k, stride, padding, dilation):
    """Kernel gradient (k, k, C, O) of a convolution as one GEMM per kernel tap.

    Tap (i, j) of the gradient is ``sum_{b,r,c} xpad[b, s*r + d*i, s*c + d*j, :]^T g[b, r, c, :]``,
    a (C, N) x (N, O) matrix product over the N = B * h * w output cells. XLA:CPU otherwise
    lowers this gradient to a convolution whose window is the whole output map (with the
    dilation turned into a window stride), which runs several times slower than GEMMs.
    """
    b, ho, wo, cout = g.shape
    c = x.shape[-1]
    s, d = stride, dilation
    xp = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    g2 = g.reshape(b * ho * wo, cout)
    taps = []
    for i in range(k):
        for j in range(k):
            t = jax.lax.slice(
                xp,
                (0, i * d, j * d, 0),
                (b, i * d + s * (ho - 1) + 1, j * d + s * (wo - 1) + 1, c),
                (1, s, s, 1),
            )
            taps.append(
                jax.lax.dot_general(t.reshape(b * ho * wo, c), g2, (((0,), (0,)), ((), ())))
            )
    return jnp.stack(taps).reshape(k, k, c, cout)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _gemm_grad_conv(x, kernel, stride, padding, dilation):
    """``lax.conv_general_dilated`` (NHWC, HWIO) whose kernel gradient is :func:`_kernel_grad`."""
    return _lax_conv(x, kernel, stride, padding, dilation)


def _gemm_grad_conv_fwd(x, kernel, stride, padding, dilation):
    return _lax_conv(x, kernel, stride, padding, dilation), (x, kernel)


def _gemm_grad_conv_bwd(stride, padding, dilation, residuals, g):
    x, kernel = residuals
    _, input_vjp = jax.vjp(lambda v: _lax_conv(v, kernel, stride, padding, dilation), x)
    return input_vjp(g)[0], _kernel_grad(x, g, kernel.shape[0], stride, padding, dilation)


_gemm_grad_conv.defvjp(_gemm_grad_conv_fwd, _gemm_grad_conv_bwd)


#: below this many input channels a strided convolution runs on space-to-depth blocks.
_SPACE_TO_DEPTH_MAX_CHANNELS = 8
#: from this many kernel entries per tap (C * O) a k x k kernel gradient runs as per-tap GEMMs.
_GEMM_GRAD_MIN_CHANNEL_PRODUCT = 8192


def conv2d(
    x: jax.Array, kernel: jax.Array, stride: int = 1, padding: int = 0, dilation: int = 1
) -> jax.Array:
    """The detector's 2-D convolution: ``lax.conv_general_dilated`` computed the fast way.

    The function (and its gradient) is that of a symmetric-padding, square-kernel
    ``lax.conv_general_dilated`` up to float rounding; only the evaluation differs, chosen
    from measurements on XLA:CPU: strided convolutions of few input channels (the stem) run
    as stride-1 convolutions on space-to-depth blocks; strided 1 x 1 ones as a strided slice
    and a 1 x 1 convolution; 1 x 1 convolutions and k x k ones with many channels get their
    kernel gradient as per-tap GEMMs (:func:`_kernel_grad`); small k x k ones stay with XLA.

    Args:
      x: (B, H, W, C) input.
      kernel: (k, k, C, O) kernel (HWIO).
      stride: spatial stride.
      padding: zero padding on every side.
      dilation: kernel dilation.

    Returns:
      (B, (H + 2p - d(k-1) - 1) // s + 1, (W + 2p - d(k-1) - 1) // s + 1, O) output.
    """
    k = kernel.shape[0]
    if x.ndim != 4 or kernel.ndim != 4 or kernel.shape[1] != k or kernel.shape[2] != x.shape[-1]:
        raise ValueError(
            f"conv2d: expected x (B, H, W, C) and kernel (k, k, C, O), got "
            f"{tuple(x.shape)} and {tuple(kernel.shape)}"
        )
    if min(stride, dilation) < 1 or padding < 0:
        raise ValueError(
            f"conv2d: stride and dilation must be >= 1 and padding >= 0, got "
            f"{stride}, {dilation}, {padding}"
        )
    cin, cout = kernel.shape[2], kernel.shape[3]
    if k == 1 and stride > 1:
        x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
        return _gemm_grad_conv(x[:, ::stride, ::stride], kernel, 1, 0, 1)
    if stride > 1 and dilation == 1 and cin < _SPACE_TO_DEPTH_MAX_CHANNELS:
        return _space_to_depth_conv(x, kernel, stride, padding)
    if k == 1 or cin * cout >= _GEMM_GRAD_MIN_CHANNEL_PRODUCT:
        return _gemm_grad_conv(x, kernel, stride, padding, dilation)
    return _lax_conv(x, kernel, stride, padding, dilation)


def _nnx_conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count=1,
    precision=None,
    **kwargs,
):
    """The ``conv_general_dilated`` hook of the detector's ``nnx.Conv`` layers (calls conv2d)."""
    del dimension_numbers, precision, kwargs  # nnx.Conv passes NHWC/HWIO and the defaults
    strides, dil = tuple(window_strides), tuple(rhs_dilation or (1, 1))
    pads = tuple(tuple(p) for p in padding) if not isinstance(padding, str) else None
    if (
        pads is None
        or len({*pads}) != 1
        or pads[0][0] != pads[0][1]
        or len(set(strides)) != 1
        or len(set(dil)) != 1
        or tuple(lhs_dilation or (1, 1)) != (1, 1)
        or feature_group_count != 1
    ):
        raise ValueError(
            f"ResNetDetector convolution: unsupported strides {strides}, padding "
            f"{padding}, dilation {dil}"
        )
    return conv2d(lhs, rhs, strides[0], pads[0][0], dil[0])


def _max_pool_taps(xp, k, stride, ho, wo):
    b, _, _, c = xp.shape
    return [
        jax.lax.slice(
            xp,
            (0, i, j, 0),
            (b, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, c),
            (1, stride, stride, 1),
        )
        for i in range(k)
        for j in range(k)
    ]


def _max_pool_forward(x, k, stride, padding):
    return jax.lax.reduce_window(
        x,
        -jnp.inf,
        jax.lax.max,
        (1, k, k, 1),
        (1, stride, stride, 1),
        ((0, 0), (padding, padding), (padding, padding), (0, 0)),
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def max_pool(x: jax.Array, k: int, stride: int, padding: int) -> jax.Array:
    """k x k max pooling with -inf padding, (B, H, W, C) -> (B, ho, wo, C).

    The same function and gradient as ``nnx.max_pool`` (``lax.reduce_window`` with ``max``):
    the gradient of each window goes to the first maximal element in row-major window order,
    as XLA's select-and-scatter does. The gradient is computed as k * k masked strided
    copies summed together, which XLA:CPU evaluates much faster than its generic
    select-and-scatter lowering.
    """
    return _max_pool_forward(x, k, stride, padding)


def _max_pool_fwd(x, k, stride, padding):
    y = _max_pool_forward(x, k, stride, padding)
    return y, (x, y)


def _max_pool_bwd(k, stride, padding, residuals, g):
    x, y = residuals
    b, h, w, c = x.shape
    ho, wo = y.shape[1:3]
    xp = jnp.pad(
        x, ((0, 0), (padding, padding), (padding, padding), (0, 0)), constant_values=-jnp.inf
    )
    hp, wp = xp.shape[1:3]
    # the first maximal tap from one running (max, index) pass over the taps; comparing taps
    # with ``y`` instead could match nothing where XLA recomputes a fused producer of x with
    # other rounding.
    taps = _max_pool_taps(xp, k, stride, ho, wo)
    best, first = taps[0], jnp.zeros(y.shape, jnp.int32)
    for t, tap in enumerate(taps[1:], start=1):
        larger = tap > best
        best, first = jnp.where(larger, tap, best), jnp.where(larger, t, first)
    dxp = jnp.zeros(xp.shape, g.dtype)
    for t in range(k * k):
        i, j = divmod(t, k)
        hi_h, hi_w = hp - i - stride * (ho - 1) - 1, wp - j - stride * (wo - 1) - 1
        dxp = dxp + jax.lax.pad(
            jnp.where(first == t, g, 0.0),
            jnp.zeros((), g.dtype),
            ((0, 0, 0), (i, hi_h, stride - 1), (j, hi_w, stride - 1), (0, 0, 0)),
        )
    return (dxp[:, padding : padding + h, padding : padding + w],)


max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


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
        conv_general_dilated=_nnx_conv_general_dilated,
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
        if stride != 1 or cin != planes:
            self.downsample_conv = nnx.data(_conv(cin, planes, 1, stride, rngs=rngs))
            self.downsample_bn = nnx.data(_bn(planes, rngs=rngs))
        else:
            self.downsample_conv = nnx.data(None)
            self.downsample_bn = nnx.data(None)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample_conv is not None:
            x = self.downsample_bn(self.downsample_conv(x))
        return jax.nn.relu(x + y)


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
        if stride != 1 or cin != cout:
            self.downsample_conv = nnx.data(_conv(cin, cout, 1, stride, rngs=rngs))
            self.downsample_bn = nnx.data(_bn(cout, rngs=rngs))
        else:
            self.downsample_conv = nnx.data(None)
            self.downsample_bn = nnx.data(None)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = jax.nn.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        if self.downsample_conv is not None:
            x = self.downsample_bn(self.downsample_conv(x))
        return jax.nn.relu(x + y)


_BLOCKS = {"basic": BasicBlock, "bottleneck": Bottleneck}


class ResNetDetector(nnx.Module):
    """ResNet backbone at output stride 8 with a sigmoid part head.

    Args:
      stage_sizes: number of blocks in each of the 4 stages.
      block: "basic" or "bottleneck".
      in_channels: 1 (depth), 3 (RGB) or 4 (RGB-D).
      width: channels of the stem and the first stage (64 is the standard ResNet); stage k has
        ``width * 2**k`` planes.
      num_joints: number of part score maps.
      locref: add the location-refinement head (two offsets per joint and cell).
      head_bias_init: initial logit of the part head (a low prior keeps early training
        stable when positives are rare).
      rngs: parameter initialisation randomness.

    Calling the module on ``x`` of shape (B, H, W, in_channels) float32 (normalised as in
    :func:`mvpose_jax.detector.inputs.prepare_inputs`) returns a dict with ``"logits"``
    (B, ceil(H/8), ceil(W/8), J) and, when ``locref``, ``"locref"`` (B, h, w, J, 2) offsets
    in units of :data:`mvpose_jax.detector.targets.LOCREF_STDEV` pixels.
    """

    def __init__(
        self,
        stage_sizes: Sequence[int],
        block: str = "basic",
        *,
        in_channels: int = 4,
        width: int = 64,
        num_joints: int = NUM_JOINTS,
        locref: bool = False,
        head_bias_init: float = -4.0,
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
        self.in_channels = in_channels
        self.num_joints = num_joints
        block_cls = _BLOCKS[block]
        self.stem_conv = _conv(in_channels, width, 7, 2, rngs=rngs)
        self.stem_bn = _bn(width, rngs=rngs)
        stages = []
        cin = width
        prev_dilation = 1
        for k, (n, stride, dilation) in enumerate(
            zip(stage_sizes, _STAGE_STRIDES, _STAGE_DILATIONS)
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
        self.stages = nnx.List(stages)
        self.feature_channels = cin
        self.head = nnx.Conv(
            cin,
            num_joints,
            (1, 1),
            padding=((0, 0), (0, 0)),
            conv_general_dilated=_nnx_conv_general_dilated,
            kernel_init=nnx.initializers.normal(0.01),
            bias_init=nnx.initializers.constant(head_bias_init),
            rngs=rngs,
        )
        if locref:
            self.locref_head = nnx.data(
                nnx.Conv(
                    cin,
                    2 * num_joints,
                    (1, 1),
                    padding=((0, 0), (0, 0)),
                    conv_general_dilated=_nnx_conv_general_dilated,
                    kernel_init=nnx.initializers.normal(0.01),
                    rngs=rngs,
                )
            )
        else:
            self.locref_head = nnx.data(None)

    def features(self, x: jax.Array) -> jax.Array:
        """(B, H, W, C) input -> (B, ceil(H/8), ceil(W/8), feature_channels)."""
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"ResNetDetector: expected input (B, H, W, {self.in_channels}), "
                f"got shape {tuple(x.shape)}"
            )
        x = jax.nn.relu(self.stem_bn(self.stem_conv(x)))
        x = max_pool(x, 3, 2, 1)
        for stage in self.stages:
            for blk in stage:
                x = blk(x)
        return x

    def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
        f = self.features(x)
        out = {"logits": self.head(f)}
        if self.locref_head is not None:
            loc = self.locref_head(f)
            out["locref"] = loc.reshape(*loc.shape[:-1], self.num_joints, 2)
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
        :data:`ARCHITECTURES`), ``width``, ``locref`` and optionally ``head_bias_init``.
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
    abstract = nnx.eval_shape(
        lambda: ResNetDetector(
            stages,
            block,
            in_channels=MODALITY_CHANNELS[modality],
            width=int(model_cfg["width"]),
            locref=bool(model_cfg.get("locref", False)),
            head_bias_init=head_bias,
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
    rng = np.random.default_rng(seed)
    last_bn = "bn2" if block == "basic" else "bn3"

    def fill(path, var):
        names = [str(p) for p in path]
        shape, dtype = var.shape, var.dtype
        leaf, owner = names[-1], names[-2] if len(names) > 1 else ""
        is_head = names[0] in ("head", "locref_head")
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
