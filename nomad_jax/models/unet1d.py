"""The 1D conditional U-Net noise predictor (diffusion_policy `ConditionalUnet1D`), in (B, T, C) layout.

Names mirror the PyTorch module with list indices folded into names: `down_modules.1.0.blocks.0.block.1`
is `down_modules_1_0/blocks_0/block_1`. Reference topology kept exactly, including its quirks: the level-0
skip is computed and never used, and every up level upsamples.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from nomad_jax.config import ModelConfig
from nomad_jax.models.layers import MatmulConv1D, MatmulConvTranspose1D, mish


def _conv(features: int, k: int, name: str, impl: str, strides: int = 1, padding=None) -> MatmulConv1D:
    return MatmulConv1D(features, k, strides, padding or (k // 2, k // 2), impl, name=name)


def _dense(features: int, name: str) -> nn.Dense:
    return nn.Dense(features, name=name)


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """SinusoidalPosEmb: (B,) -> (B, dim), sin half first, f_i = exp(-i ln(10000) / (dim/2 - 1))."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(jnp.log(10000.0) / (half - 1)))
    arg = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


class Conv1dBlock(nn.Module):
    """Conv1d(k, same) -> GroupNorm(groups, eps 1e-5) -> Mish."""

    features: int
    kernel_size: int
    groups: int
    impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        x = _conv(self.features, self.kernel_size, "block_0", self.impl)(x)
        return mish(nn.GroupNorm(num_groups=self.groups, epsilon=1e-5, name="block_1")(x))


class ConditionalResidualBlock1D(nn.Module):
    """FiLM with bias only (cond_predict_scale=False): Mish -> Linear on the condition, added per channel.

    `film(cond)` is the condition's per-channel bias and `__call__(x, bias)` the block given it, so a
    sampler computes every step's biases at once, before its denoising loop (they depend on the timestep
    and the context only)."""

    in_features: int
    features: int
    kernel_size: int
    groups: int
    impl: str = "auto"

    def setup(self):
        self.blocks_0 = Conv1dBlock(self.features, self.kernel_size, self.groups, self.impl)
        self.cond_encoder_1 = _dense(self.features, None)
        self.blocks_1 = Conv1dBlock(self.features, self.kernel_size, self.groups, self.impl)
        if self.in_features != self.features:
            self.residual_conv = _conv(self.features, 1, None, self.impl)

    def film(self, cond: jax.Array) -> jax.Array:
        """cond (..., cond_dim) -> bias (..., features)."""
        return self.cond_encoder_1(mish(cond))

    def __call__(self, x: jax.Array, bias: jax.Array) -> jax.Array:
        """x (B, T, C_in), bias (B or 1, features) -> (B, T, features)."""
        h = self.blocks_1(self.blocks_0(x) + bias[:, None, :])
        return h + (x if self.in_features == self.features else self.residual_conv(x))


class ConditionalUnet1D(nn.Module):
    """sample (B, T, A), timestep, global_cond (B, D) -> predicted noise (B, T, A); as two halves,
    `film(timestep, global_cond)` (every residual block's bias: what depends on the condition only) and
    `denoise(sample, biases)`."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        k, g, dims, impl = cfg.unet_kernel_size, cfg.unet_groups, cfg.down_dims, cfg.conv_impl
        self.diffusion_step_encoder_1 = _dense(cfg.diffusion_step_embed_dim * 4, None)
        self.diffusion_step_encoder_3 = _dense(cfg.diffusion_step_embed_dim, None)
        blocks, c = [], cfg.action_dim  # in the order the forward pass uses them

        def res(name, c_in, f):
            blocks.append(ConditionalResidualBlock1D(c_in, f, k, g, impl, name=name))

        for lvl, d in enumerate(dims):
            res(f"down_modules_{lvl}_0", c, d), res(f"down_modules_{lvl}_1", d, d)
            c = d
        res("mid_modules_0", c, c), res("mid_modules_1", c, c)
        for lvl, d in enumerate(reversed(dims[:-1])):
            res(f"up_modules_{lvl}_0", 2 * c, d), res(f"up_modules_{lvl}_1", d, d)
            c = d
        self.res_blocks = blocks
        self.downsample = [Downsample1d(d, impl, name=f"down_modules_{lvl}_2") for lvl, d in enumerate(dims[:-1])]
        self.upsample = [Upsample1d(d, impl, name=f"up_modules_{lvl}_2")
                         for lvl, d in enumerate(reversed(dims[:-1]))]
        self.final_conv_0 = Conv1dBlock(dims[0], k, g, impl)
        self.final_conv_1 = _conv(cfg.action_dim, 1, None, impl)

    def film(self, timestep: jax.Array, global_cond: jax.Array) -> tuple[jax.Array, ...]:
        """timestep (B,) or scalar int, global_cond (B, D) -> one bias (B, C) per residual block."""
        cfg = self.config
        t = jnp.broadcast_to(jnp.asarray(timestep), global_cond.shape[:1])
        emb = timestep_embedding(t, cfg.diffusion_step_embed_dim).astype(global_cond.dtype)  # keeps bf16 in bf16
        emb = self.diffusion_step_encoder_3(mish(self.diffusion_step_encoder_1(emb)))
        cond = jnp.concatenate([emb, global_cond], axis=-1)
        return tuple(b.film(cond) for b in self.res_blocks)

    def denoise(self, sample: jax.Array, biases: tuple[jax.Array, ...]) -> jax.Array:
        """sample (B, T, A) + `film`'s biases (each (B or 1, C)) -> predicted noise (B, T, A)."""
        levels = len(self.config.down_dims)
        if sample.shape[1] % 2 ** (levels - 1):
            raise ValueError(f"horizon {sample.shape[1]} must be divisible by {2 ** (levels - 1)}")
        blocks = iter(zip(self.res_blocks, biases))

        def res(x):
            block, bias = next(blocks)
            return block(x, bias)

        x, skips = sample, []
        for lvl in range(levels):
            x = res(res(x))
            skips.append(x)
            if lvl < levels - 1:
                x = self.downsample[lvl](x)
        x = res(res(x))
        for lvl in range(levels - 1):
            x = res(res(jnp.concatenate([x, skips.pop()], axis=-1)))
            x = self.upsample[lvl](x)
        return self.final_conv_1(self.final_conv_0(x))

    def __call__(self, sample: jax.Array, timestep: jax.Array, global_cond: jax.Array) -> jax.Array:
        return self.denoise(sample, self.film(timestep, global_cond.astype(sample.dtype)))


class Downsample1d(nn.Module):
    """Conv1d(C, C, 3, stride 2, padding 1): explicit (1, 1) padding; 'SAME' would pad (0, 1)."""

    features: int
    impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        return _conv(self.features, 3, "conv", self.impl, strides=2, padding=(1, 1))(x)


class Upsample1d(nn.Module):
    """ConvTranspose1d(C, C, 4, stride 2, padding 1): doubles the length."""

    features: int
    impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        return MatmulConvTranspose1D(self.features, 4, 2, 1, self.impl, name="conv")(x)
