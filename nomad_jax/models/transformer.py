"""Pre-LN Transformer encoder layers matching torch.nn.TransformerEncoderLayer(norm_first=True).

Names mirror the PyTorch layer: `self_attn.in_proj` (q, k, v stacked, one matmul), `self_attn.out_proj`,
`linear1`, `linear2`, `norm1`, `norm2`. Exact (erf) GELU, LayerNorm eps 1e-5.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

_dense = nn.Dense


class SelfAttention(nn.Module):
    num_heads: int
    dropout: float = 0.1

    @nn.compact
    def __call__(self, x: jax.Array, key_valid: jax.Array, train: bool = False) -> jax.Array:
        """x (B, L, D); key_valid (B, L) bool, True = this token may be attended to."""
        b, l, d = x.shape
        h = self.num_heads
        qkv = nn.Dense(3 * d, name="in_proj")(x)
        q, k, v = jnp.split(qkv.reshape(b, l, 3, h, d // h), 3, axis=2)
        q, k, v = q[:, :, 0], k[:, :, 0], v[:, :, 0]  # (B, L, H, Dh)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q * (d // h) ** -0.5, k)
        logits = jnp.where(key_valid[:, None, None, :], logits, jnp.finfo(logits.dtype).min)
        w = nn.Dropout(self.dropout)(jax.nn.softmax(logits, axis=-1), deterministic=not train)
        out = jnp.einsum("bhqk,bkhd->bqhd", w, v).reshape(b, l, d)
        return nn.Dense(d, name="out_proj")(out)


class EncoderLayer(nn.Module):
    num_heads: int
    ff_dim: int
    dropout: float = 0.1

    @nn.compact
    def __call__(self, x: jax.Array, key_valid: jax.Array, train: bool = False) -> jax.Array:
        """(B, L, D) -> (B, L, D): x + Drop(MHA(LN1 x)), then x + Drop(W2 Drop(GELU(W1 LN2 x)))."""
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=not train)  # noqa: E731
        d = x.shape[-1]
        y = nn.LayerNorm(epsilon=1e-5, name="norm1")(x)
        x = x + drop(SelfAttention(self.num_heads, self.dropout, name="self_attn")(y, key_valid, train))
        y = nn.LayerNorm(epsilon=1e-5, name="norm2")(x)
        y = drop(nn.gelu(_dense(self.ff_dim, name="linear1")(y), approximate=False))
        return x + drop(_dense(d, name="linear2")(y))


def sinusoidal_table(length: int, dim: int) -> jax.Array:
    """(length, dim) table: PE[p, 2i] = sin(p w_i), PE[p, 2i+1] = cos(p w_i), w_i = 10000^(-2i/dim)."""
    pos = jnp.arange(length, dtype=jnp.float32)[:, None]
    div = jnp.exp(jnp.arange(0, dim, 2, dtype=jnp.float32) * (-jnp.log(10000.0) / dim))
    pe = jnp.zeros((length, dim), jnp.float32)
    pe = pe.at[:, 0::2].set(jnp.sin(pos * div))
    return pe.at[:, 1::2].set(jnp.cos(pos * div))
