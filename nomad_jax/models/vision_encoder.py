"""The goal-masked observation encoder (reference `NoMaD_ViNT`)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from nomad_jax.config import ModelConfig
from nomad_jax.models.convnet import ConvNet
from nomad_jax.models.efficientnet import EfficientNet
from nomad_jax.models.transformer import EncoderLayer, sinusoidal_table


def backbone(cfg: ModelConfig) -> nn.Module:
    """The image backbone `cfg.backbone` names, unbound: (N, H, W, C) -> (N, features)."""
    if cfg.backbone == "convnet":
        return ConvNet(cfg.convnet_widths, cfg.convnet_pool, cfg.conv_impl)
    return EfficientNet(width=cfg.width_coefficient, depth=cfg.depth_coefficient, drop_connect_rate=cfg.drop_connect_rate,
                        dropout_rate=cfg.efficientnet_dropout, depthwise_impl=cfg.depthwise_impl, conv_impl=cfg.conv_impl,
                        chunk=cfg.encoder_chunk, shards=cfg.batch_shards)


class Layers(nn.Module):
    """`sa_encoder`: a stack of pre-LN layers, no final norm (torch nn.TransformerEncoder, norm=None)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x: jax.Array, key_valid: jax.Array, train: bool = False) -> jax.Array:
        cfg = self.config
        for i in range(cfg.num_layers):
            x = EncoderLayer(cfg.num_heads, cfg.ff_dim_factor * cfg.encoding_size, cfg.transformer_dropout,
                             name=f"layers_{i}")(x, key_valid, train)
        return x


class VisionEncoder(nn.Module):
    """obs (B, T, H, W, 3) + goal (B, H, W, 3) + goal_mask (B,) -> context c_t (B, D).

    Tokens are [o_{t-T+1}, ..., o_t, g] plus a sinusoidal position table times `config.position_scale`
    (1 in the reference, whose table of amplitude 1 then outweighs tokens of std ~0.2). `goal_mask=True` hides the goal
    token as a key in every layer and from the readout, so c_t then does not depend on the goal image.
    Readout (`config.readout`): "mean", the reference's masked mean over the output tokens; "goal", the
    goal token's output where the goal is shown and the mean over the observation tokens where it is
    hidden (the goal is then not one fifth of a mean; docs/deviations.md); "goal_plus_mean", that mean
    over the observation tokens plus, where the goal is shown, the goal token's output: the goal-shown
    c_t then holds the context too, and the goal is an offset on the undirected c_t.
    """

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.obs_encoder = backbone(cfg)
        self.goal_encoder = backbone(cfg)
        dense = lambda: nn.Dense(cfg.encoding_size)  # noqa: E731
        self.compress_obs_enc = dense()
        self.compress_goal_enc = dense()
        self.sa_encoder = Layers(cfg)

    def __call__(self, obs: jax.Array, goal: jax.Array, goal_mask: jax.Array, train: bool = False) -> jax.Array:
        b, t = obs.shape[:2]
        if t != self.config.num_frames:
            raise ValueError(f"obs has {t} frames, the model expects context_size + 1 = {self.config.num_frames}")
        return self.fuse(self.obs_tokens(obs, train), obs[:, -1], goal, goal_mask, train)

    def obs_tokens(self, obs: jax.Array, train: bool = False) -> jax.Array:
        """(B, T, H, W, 3) -> (B, T, D): one token per frame."""
        b, t = obs.shape[:2]
        tok = self.compress_obs_enc(self.obs_encoder(obs.reshape((b * t,) + obs.shape[2:]), train))
        return tok.reshape(b, t, -1)

    def fuse(self, obs_tok: jax.Array, current: jax.Array, goal: jax.Array | None, goal_mask: jax.Array,
             train: bool = False) -> jax.Array:
        """Observation tokens (B, T, D) + current frame and goal (B, H, W, 3) -> c_t (B, D).

        `goal=None` (with every goal hidden) skips the goal encoder: a hidden goal token is masked as a
        key and left out of the readout, so its value never reaches c_t, and zeros stand in for it.
        """
        cfg = self.config
        b, t = obs_tok.shape[:2]
        if goal is None:
            goal_tok = jnp.zeros((b, 1, obs_tok.shape[-1]), obs_tok.dtype)
        else:  # goal-fusion token: current frame and goal stacked on channels (current first)
            goal_tok = self.compress_goal_enc(self.goal_encoder(jnp.concatenate([current, goal], axis=-1), train))
            goal_tok = goal_tok[:, None]
        tokens = jnp.concatenate([obs_tok, goal_tok], axis=1)
        tokens = tokens + cfg.position_scale * sinusoidal_table(t + 1, cfg.encoding_size)[None].astype(tokens.dtype)
        goal_mask = jnp.asarray(goal_mask, bool).reshape(b)
        key_valid = jnp.concatenate([jnp.ones((b, t), bool), ~goal_mask[:, None]], axis=1)
        tokens = self.sa_encoder(tokens, key_valid, train)
        if cfg.readout == "mean":  # masked mean pool (the reference's 5/4-rescaled mean is exactly this)
            w = key_valid.astype(tokens.dtype)[..., None]
            return jnp.sum(tokens * w, axis=1) / jnp.sum(w, axis=1)
        obs_mean, goal_out = jnp.mean(tokens[:, :t], axis=1), tokens[:, -1]
        if cfg.readout == "goal":
            return jnp.where(goal_mask[:, None], obs_mean, goal_out)
        return obs_mean + jnp.where(goal_mask[:, None], 0.0, goal_out)
