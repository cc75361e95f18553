"""Small building blocks shared by the encoders and the U-Net."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn


def swish(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(x)


def mish(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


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
        impl = self.impl
        if impl == "auto":
            impl = "shift" if jax.default_backend() == "cpu" else "conv"
        if impl == "conv":
            return jax.lax.conv_general_dilated(
                x, kernel.astype(x.dtype), (s, s), "SAME",
                dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=c)
        if impl != "shift":
            raise ValueError(f"unknown depthwise_impl {impl!r}")
        h, w = x.shape[1], x.shape[2]
        pads = []
        for n in (h, w):  # TF SAME: extra pixel at the bottom / right
            out = -(-n // s)
            total = max((out - 1) * s + k - n, 0)
            pads.append((total // 2, total - total // 2, out))
        (ph0, ph1, oh), (pw0, pw1, ow) = pads
        xp = jnp.pad(x, ((0, 0), (ph0, ph1), (pw0, pw1), (0, 0)))
        kernel = kernel.astype(x.dtype)
        y = None
        for i in range(k):
            for j in range(k):
                patch = jax.lax.slice(
                    xp, (0, i, j, 0), (xp.shape[0], i + (oh - 1) * s + 1, j + (ow - 1) * s + 1, c),
                    (1, s, s, 1))
                term = patch * kernel[i, j, 0]
                y = term if y is None else y + term
        return y
