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
    """FiLM with bias only (cond_predict_scale=False): Mish -> Linear on the condition, added per channel."""

    features: int
    kernel_size: int
    groups: int
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        """x (B, T, C_in), cond (B, cond_dim) -> (B, T, features)."""
        h = Conv1dBlock(self.features, self.kernel_size, self.groups, self.impl, name="blocks_0")(x)
        h = h + _dense(self.features, "cond_encoder_1")(mish(cond))[:, None, :]
        h = Conv1dBlock(self.features, self.kernel_size, self.groups, self.impl, name="blocks_1")(h)
        res = x if x.shape[-1] == self.features else _conv(self.features, 1, "residual_conv", self.impl)(x)
        return h + res


class ConditionalUnet1D(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, sample: jax.Array, timestep: jax.Array, global_cond: jax.Array) -> jax.Array:
        """sample (B, T, A), timestep (B,) or scalar int, global_cond (B, D) -> predicted noise (B, T, A)."""
        cfg = self.config
        k, g, dims, impl = cfg.unet_kernel_size, cfg.unet_groups, cfg.down_dims, cfg.conv_impl
        if sample.shape[1] % 2 ** (len(dims) - 1):
            raise ValueError(f"horizon {sample.shape[1]} must be divisible by {2 ** (len(dims) - 1)}")
        b = sample.shape[0]
        t = jnp.broadcast_to(jnp.asarray(timestep), (b,))
        emb = timestep_embedding(t, cfg.diffusion_step_embed_dim).astype(sample.dtype)  # keeps bf16 in bf16
        emb = _dense(cfg.diffusion_step_embed_dim * 4, "diffusion_step_encoder_1")(emb)
        emb = _dense(cfg.diffusion_step_embed_dim, "diffusion_step_encoder_3")(mish(emb))
        cond = jnp.concatenate([emb, global_cond.astype(emb.dtype)], axis=-1)
        res = lambda f, name: ConditionalResidualBlock1D(f, k, g, impl, name=name)  # noqa: E731

        x, skips = sample, []
        for lvl, d in enumerate(dims):
            x = res(d, f"down_modules_{lvl}_1")(res(d, f"down_modules_{lvl}_0")(x, cond), cond)
            skips.append(x)
            if lvl < len(dims) - 1:
                x = Downsample1d(d, impl, name=f"down_modules_{lvl}_2")(x)
        x = res(dims[-1], "mid_modules_1")(res(dims[-1], "mid_modules_0")(x, cond), cond)
        for lvl, d in enumerate(reversed(dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = res(d, f"up_modules_{lvl}_1")(res(d, f"up_modules_{lvl}_0")(x, cond), cond)
            x = Upsample1d(d, impl, name=f"up_modules_{lvl}_2")(x)
        x = Conv1dBlock(dims[0], k, g, impl, name="final_conv_0")(x)
        return _conv(sample.shape[-1], 1, "final_conv_1", impl)(x)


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
