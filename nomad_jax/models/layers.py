"""Small building blocks shared by the encoders and the U-Net."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from nomad_jax.config import CONV_IMPLS, DEPTHWISE_IMPLS


def swish(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(x)


def mish(x: jax.Array) -> jax.Array:
    """x tanh(softplus(x)) with one exponential: tanh(log(1 + e)) = n / (n + 2), n = e (e + 2), e = exp(x).
    Within 4e-7 relative of the composition and 9-18 % faster in the sampler on XLA:CPU (docs/performance.md);
    above x = 20 the ratio is 1 in float32, and the clamp keeps e^2 finite."""
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


def group_count(channels: int, per_group: int = 16) -> int:
    """Reference `replace_bn_with_gn`: num_groups = C // 16 (24 ch -> 1 group, 40 ch -> 2 groups of 20).

    For the scaled-down variants, where C // 16 may not divide C, the largest divisor below it is used;
    every EfficientNet-B0 width divides exactly, so the reference model is unaffected.
    """
    g = max(1, channels // per_group)
    while channels % g:
        g -= 1
    return g


class DepthwiseConv2D(nn.Module):
    """k x k depthwise conv, TF-'SAME' padding, no bias. Kernel (k, k, 1, C) as flax.linen.Conv's.

    `impl="shift"` computes it as k*k strided slices times per-channel weights; on XLA:CPU that is ~7x
    faster than `feature_group_count=C`, forward and backward, with the same result.
    """

    kernel_size: int
    strides: int = 1
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, c = self.kernel_size, self.strides, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, c))
        impl = chosen(self.impl, "depthwise_impl", DEPTHWISE_IMPLS)
        if impl == "conv":
            return jax.lax.conv_general_dilated(
                x, kernel.astype(x.dtype), (s, s), "SAME",
                dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=c)
        return depthwise_shift(x, kernel[:, :, 0, :].astype(x.dtype), s)


def _same_pads(n: int, k: int, s: int) -> tuple[int, int, int]:
    """TF-SAME padding (lo, hi) and output size for one spatial dimension."""
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2, out


def _patches(x: jax.Array, k: int, s: int) -> list[jax.Array]:
    """The k*k strided windows of a TF-SAME padded NHWC input, row-major over (i, j)."""
    (ph0, ph1, oh), (pw0, pw1, ow) = _same_pads(x.shape[1], k, s), _same_pads(x.shape[2], k, s)
    xp = jnp.pad(x, ((0, 0), (ph0, ph1), (pw0, pw1), (0, 0)))
    return [jax.lax.slice(xp, (0, i, j, 0), (xp.shape[0], i + (oh - 1) * s + 1, j + (ow - 1) * s + 1, x.shape[3]),
                          (1, s, s, 1)) for i in range(k) for j in range(k)]


def chosen(impl: str, field: str, allowed: tuple[str, ...]) -> str:
    """`impl`, one of `allowed` but "auto": a layer computes what the program chose for its platform
    (`ModelConfig.for_platform`, applied where a program is built), never the process's default backend."""
    if impl == "auto":
        raise ValueError(f"{field}='auto' reached a layer: build the model from config.for_platform(platform), "
                         "which chooses the form for the devices the program runs on")
    if impl not in allowed:
        raise ValueError(f"{field}={impl!r}: must be one of {', '.join(a for a in allowed if a != 'auto')}")
    return impl


def conv_impl(impl: str) -> str:
    """"matmul" or "conv" (ModelConfig.conv_impl, as chosen for the program's platform)."""
    return chosen(impl, "conv_impl", CONV_IMPLS)


class MatmulConv2D(nn.Module):
    """k x k conv, TF-SAME, as one matmul over k*k stacked windows (1x1: a plain matmul), or (`impl`
    "conv", the accelerators' "auto") as the native convolution.

    Same parameters as flax.linen.Conv (kernel (k, k, C_in, C_out), optional bias) and the same result;
    on XLA:CPU the matmul form's backward pass is 4-5x faster than the convolution's (the weight gradient
    of a conv runs through a slow path there).
    """

    features: int
    kernel_size: int = 1
    strides: int = 1
    use_bias: bool = False
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, c, s = self.kernel_size, x.shape[-1], self.strides
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features)).astype(x.dtype)
        if conv_impl(self.impl) == "conv":
            y = jax.lax.conv_general_dilated(x, kernel, (s, s), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        else:
            cols = x if k == 1 and s == 1 else jnp.concatenate(_patches(x, k, s), axis=-1)
            y = matmul(cols.reshape(-1, k * k * c), kernel.reshape(k * k * c, self.features))
            y = y.reshape(cols.shape[:-1] + (self.features,))
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(x.dtype)
        return y


def _tap_sum(xp: jax.Array, kernel: jax.Array, s: int, oh: int, ow: int) -> jax.Array:
    """sum_ij xp[:, i + s*h, j + s*w, :] * kernel[i, j]  ->  (N, oh, ow, C)."""
    k, y = kernel.shape[0], None
    for i in range(k):
        for j in range(k):
            patch = jax.lax.slice(xp, (0, i, j, 0), (xp.shape[0], i + (oh - 1) * s + 1, j + (ow - 1) * s + 1,
                                                     xp.shape[3]), (1, s, s, 1))
            y = patch * kernel[i, j] if y is None else y + patch * kernel[i, j]
    return y


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def depthwise_shift(x: jax.Array, kernel: jax.Array, s: int) -> jax.Array:
    """Depthwise k x k conv, TF-SAME, stride s: x (N, H, W, C), kernel (k, k, C) -> (N, H/s, W/s, C).

    A hand-written backward pass: the input gradient is the same tap sum over the (dilated) output
    gradient with the flipped kernel, the kernel gradient one reduction per tap. Autodiff of the tap sum
    keeps and transposes every strided slice, which is 2-3x slower on XLA:CPU for large feature maps.
    """
    return _depthwise_fwd(x, kernel, s)[0]


def _depthwise_fwd(x, kernel, s):
    k = kernel.shape[0]
    (a0, a1, oh), (b0, b1, ow) = _same_pads(x.shape[1], k, s), _same_pads(x.shape[2], k, s)
    xp = jnp.pad(x, ((0, 0), (a0, a1), (b0, b1), (0, 0)))
    return _tap_sum(xp, kernel, s, oh, ow), (x, kernel)


def _depthwise_bwd(s, res, g):
    x, kernel = res
    k, (n, h, w, c) = kernel.shape[0], x.shape
    (a0, a1, oh), (b0, b1, ow) = _same_pads(h, k, s), _same_pads(w, k, s)
    xp = jnp.pad(x, ((0, 0), (a0, a1), (b0, b1), (0, 0)))
    dk = jnp.stack([jnp.stack([
        jnp.sum(jax.lax.slice(xp, (0, i, j, 0), (n, i + (oh - 1) * s + 1, j + (ow - 1) * s + 1, c), (1, s, s, 1)) * g,
                axis=(0, 1, 2)) for j in range(k)]) for i in range(k)])
    if s > 1:  # dilate: the output gradient back on the input grid
        g = jnp.zeros((n, (oh - 1) * s + 1, (ow - 1) * s + 1, c), g.dtype).at[:, ::s, ::s].set(g)
    hp, wp = h + a0 + a1, w + b0 + b1
    gp = jnp.pad(g, ((0, 0), (k - 1, hp - g.shape[1]), (k - 1, wp - g.shape[2]), (0, 0)))
    dxp = _tap_sum(gp, kernel[::-1, ::-1], 1, hp, wp)
    return dxp[:, a0:a0 + h, b0:b0 + w], dk


depthwise_shift.defvjp(_depthwise_fwd, _depthwise_bwd)


@jax.custom_vjp
def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """(M, K) @ (K, N) whose weight gradient x^T g is computed as a sum of 64 row-block products.

    XLA:CPU runs one x^T g with a contraction over M ~ 10^5 rows (a conv's weight gradient) 2-3x slower
    than the same work split into a batch of blocks.
    """
    return x @ w


def _matmul_fwd(x, w):
    return x @ w, (x, w)


def _matmul_bwd(res, g):
    x, w = res
    m, blocks = x.shape[0], 64 if x.shape[0] >= 64 * 256 else 1
    pad = (-m) % blocks
    xb = jnp.pad(x, ((0, pad), (0, 0))).reshape(blocks, -1, x.shape[1])
    gb = jnp.pad(g, ((0, pad), (0, 0))).reshape(blocks, -1, g.shape[1])
    return g @ w.T, jnp.einsum("bmk,bmn->bkn", xb, gb).sum(0)


matmul.defvjp(_matmul_fwd, _matmul_bwd)


def _taps_1d(xp: jax.Array, k: int, s: int, out_len: int) -> jax.Array:
    """(B, L, C) padded -> (B, out_len, k * C): the k strided windows stacked on channels."""
    return jnp.concatenate([jax.lax.slice_in_dim(xp, j, j + (out_len - 1) * s + 1, s, axis=1) for j in range(k)],
                           axis=-1)


class MatmulConv1D(nn.Module):
    """torch Conv1d(k, stride, padding) in (B, L, C) as one matmul, or (`impl` "conv") as the native
    convolution; kernel (k, C_in, C_out) + bias.

    XLA:CPU's convolution costs ~10x a matmul on these tiny (L <= 8) sequences.
    """

    features: int
    kernel_size: int
    strides: int = 1
    padding: tuple[int, int] = (0, 0)
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if conv_impl(self.impl) == "conv":
            return jax.lax.conv_general_dilated(x, kernel.astype(x.dtype), (self.strides,), [tuple(self.padding)],
                                                dimension_numbers=("NWC", "WIO", "NWC")) + bias.astype(x.dtype)
        xp = jnp.pad(x, ((0, 0), self.padding, (0, 0)))
        out_len = (xp.shape[1] - k) // self.strides + 1
        cols = _taps_1d(xp, k, self.strides, out_len)
        y = matmul(cols.reshape(-1, k * c), kernel.reshape(k * c, self.features).astype(x.dtype))
        return y.reshape(x.shape[0], out_len, self.features) + bias.astype(x.dtype)


class MatmulConvTranspose1D(nn.Module):
    """torch ConvTranspose1d(k, stride, padding) in (B, L, C); kernel (k, C_out, C_in) (torch's weight
    permuted (2, 1, 0), flax's `transpose_kernel=True` layout) + bias. Dilate, pad k-1-p, correlate with
    the flipped kernel: as one matmul, or (`impl` "conv") as the native input-dilated convolution."""

    features: int
    kernel_size: int = 4
    strides: int = 2
    padding: int = 1
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, c = self.kernel_size, self.strides, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, self.features, c))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        b, length = x.shape[:2]
        pad = k - 1 - self.padding
        w = jnp.transpose(kernel[::-1], (0, 2, 1)).astype(x.dtype)  # (k, C_in, C_out), flipped
        if conv_impl(self.impl) == "conv":
            return jax.lax.conv_general_dilated(x, w, (1,), [(pad, pad)], lhs_dilation=(s,),
                                                dimension_numbers=("NWC", "WIO", "NWC")) + bias.astype(x.dtype)
        xd = jnp.zeros((b, (length - 1) * s + 1, c), x.dtype).at[:, ::s].set(x)
        xp = jnp.pad(xd, ((0, 0), (pad, pad), (0, 0)))
        out_len = xp.shape[1] - k + 1
        y = matmul(_taps_1d(xp, k, 1, out_len).reshape(-1, k * c), w.reshape(k * c, self.features))
        return y.reshape(b, out_len, self.features) + bias.astype(x.dtype)
