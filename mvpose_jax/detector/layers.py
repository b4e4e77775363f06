"""The detector's convolution and max pooling, in forms that XLA:CPU evaluates fast."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["conv2d", "max_pool", "nnx_conv_general_dilated"]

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


def nnx_conv_general_dilated(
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
