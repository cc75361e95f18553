"""A plain ConvNet backbone: the simulator recipe's cheaper alternative to EfficientNet-B0 (ModelConfig
`backbone="convnet"`; docs/deviations.md). In the distance probe it learns temporal distance from
simulator frames within 100 steps where the scaled-down EfficientNet needs 300 (docs/results.md)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from nomad_jax.models.layers import MatmulConv2D


class ConvNet(nn.Module):
    """(N, H, W, C) ImageNet-normalised pixels -> (N, F) features: per width a 3x3 stride-2 convolution
    (TF-SAME, bias), GroupNorm(min(8, width), eps 1e-5) and ReLU, then `pool`: "mean" over space (F =
    widths[-1]) or "flatten" (F = h * w * widths[-1], h = ceil(H / 2^len(widths))), which keeps where in
    the view a feature is: a turn shifts the view sideways, and a spatial mean cannot see a shift.
    `train` is accepted for EfficientNet's signature; the network has no dropout."""

    widths: tuple[int, ...] = (32, 64, 128, 128)
    pool: str = "mean"
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        for i, f in enumerate(self.widths):
            x = MatmulConv2D(f, 3, 2, use_bias=True, impl=self.conv_impl, name=f"conv_{i}")(x)
            x = nn.relu(nn.GroupNorm(num_groups=min(8, f), epsilon=1e-5, name=f"norm_{i}")(x))
        return jnp.mean(x, axis=(1, 2)) if self.pool == "mean" else x.reshape(x.shape[0], -1)
