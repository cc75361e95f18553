"""NoMaD: the vision encoder, the diffusion noise network and the distance head under one parameter tree.

Like the reference there is no end-to-end forward: call `encode`, `predict_noise` and `predict_distance`
through `model.apply(variables, ..., method=...)`. `__call__` exists only so that `init` creates every
parameter.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.config import INIT_SCHEMES, ModelConfig
from nomad_jax.models.unet1d import ConditionalUnet1D
from nomad_jax.models.vision_encoder import VisionEncoder


class DistanceHead(nn.Module):
    """`dist_pred_net`: Linear(D, D/4) ReLU Linear(D/4, D/16) ReLU Linear(D/16, 1); (B, D) -> (B,).
    `negative_slope` > 0 makes the ReLUs leaky (0: the reference)."""

    encoding_size: int
    negative_slope: float = 0.0

    @nn.compact
    def __call__(self, c: jax.Array) -> jax.Array:
        d = self.encoding_size
        x = c.reshape(-1, d)
        slope = self.negative_slope
        act = jax.nn.relu if slope == 0 else (lambda z: jax.nn.leaky_relu(z, slope))
        for i, f in ((0, d // 4), (2, d // 16)):
            x = act(nn.Dense(f, name=f"network_{i}")(x))
        return nn.Dense(1, name="network_4")(x)[:, 0]


class NoMaD(nn.Module):
    config: ModelConfig

    def setup(self):
        # "auto" forms become this process's backend's; a program compiled for other devices passes
        # `config.for_platform(platform)`, whose choices are kept
        cfg = on_this_backend(self.config)
        self.vision_encoder = VisionEncoder(cfg)
        self.noise_pred_net = ConditionalUnet1D(cfg)
        self.dist_pred_net = DistanceHead(self.config.encoding_size, self.config.distance_negative_slope)

    def encode(self, obs: jax.Array, goal: jax.Array, goal_mask: jax.Array, train: bool = False) -> jax.Array:
        """obs (B, T, H, W, 3), goal (B, H, W, 3): ImageNet-normalised float; goal_mask (B,) bool,
        True hides the goal (the paper's m = 1). Returns c_t (B, D). `train` enables dropout and
        drop-connect (needs a 'dropout' rng)."""
        check_model_images(obs, goal)
        return self.vision_encoder(obs, goal, goal_mask, train)

    def encode_goals(self, obs: jax.Array, goals: jax.Array, goal_mask: jax.Array | None = None) -> jax.Array:
        """One observation against M candidate goals, encoding the frames once.

        obs (1, T, H, W, 3), goals (M, H, W, 3), goal_mask (M,) (default: all shown) -> c (M, D); equals
        `encode` on obs tiled M times.
        """
        check_model_images(obs, goals)
        return self.goals_from_tokens(self.vision_encoder.obs_tokens(obs), obs[:, -1], goals, goal_mask)

    def frame_tokens(self, frames: jax.Array) -> jax.Array:
        """frames (N, H, W, 3) -> observation tokens (N, D): each frame's own, whatever context it sits in
        (the encoder works frame by frame), so a robot encodes each camera frame once."""
        return self.vision_encoder.obs_tokens(frames[:, None])[:, 0]

    def goals_from_tokens(self, tokens: jax.Array, current: jax.Array, goals: jax.Array,
                          goal_mask: jax.Array | None = None) -> jax.Array:
        """`encode_goals` from the context's tokens (1, T, D) and its newest frame current (1, H, W, 3)."""
        m = goals.shape[0]
        tok = jnp.broadcast_to(tokens, (m,) + tokens.shape[1:])
        current = jnp.broadcast_to(current, (m,) + current.shape[1:])
        mask = jnp.zeros((m,), bool) if goal_mask is None else goal_mask
        return self.vision_encoder.fuse(tok, current, goals, mask)

    def encode_undirected(self, obs: jax.Array) -> jax.Array:
        """obs (B, T, H, W, 3) -> c_t (B, D) with the goal hidden, without running the goal encoder;
        equals `encode` with goal_mask=True for any goal image."""
        check_model_images(obs)
        return self.undirected_from_tokens(self.vision_encoder.obs_tokens(obs))

    def undirected_from_tokens(self, tokens: jax.Array) -> jax.Array:
        """`encode_undirected` from the context's tokens (B, T, D)."""
        return self.vision_encoder.fuse(tokens, None, None, jnp.ones(tokens.shape[:1], bool))

    def predict_noise(self, noisy_actions: jax.Array, timesteps: jax.Array, context: jax.Array) -> jax.Array:
        """noisy_actions (B, T, 2) normalised deltas, timesteps (B,) or scalar int, context (B, D) -> eps (B, T, 2)."""
        return self.noise_pred_net(noisy_actions, timesteps, context)

    def noise_film(self, timesteps: jax.Array, context: jax.Array) -> tuple[jax.Array, ...]:
        """timesteps (B,), context (B, D) -> the noise network's per-block biases (each (B, C)): the part of
        `predict_noise` that does not depend on the noisy actions."""
        return self.noise_pred_net.film(timesteps, context)

    def predict_noise_with_film(self, noisy_actions: jax.Array, biases: tuple[jax.Array, ...]) -> jax.Array:
        """noisy_actions (B, T, 2) + `noise_film`'s biases (each (B or 1, C)) -> eps (B, T, 2)."""
        return self.noise_pred_net.denoise(noisy_actions, biases)

    def predict_distance(self, context: jax.Array) -> jax.Array:
        """context (B, D) -> predicted temporal distance (B,), in frames of the training data."""
        return self.dist_pred_net(context)

    def __call__(self, obs, goal, goal_mask, noisy_actions, timesteps, train: bool = False):
        c = self.encode(obs, goal, goal_mask, train)
        return self.predict_noise(noisy_actions, timesteps, c), self.predict_distance(c)


def check_model_images(*images) -> None:
    """The encoders take ImageNet-normalised float images (`data.preprocess.to_model_input` of uint8 RGB
    frames); raw uint8 frames would run and give a meaningless context, so they are refused."""
    for x in images:
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"model images must be ImageNet-normalised floats (nomad_jax.data.preprocess."
                            f"to_model_input of uint8 RGB frames), got {x.dtype}")


def on_this_backend(config: ModelConfig) -> ModelConfig:
    """`config` as a program built in this process for its default backend computes it: its "auto" forms
    made (`ModelConfig.for_platform`), explicit ones and its batch shards kept, so it is idempotent and a
    config already made for other devices (a TPU step compiled on a CPU host) passes through unchanged.
    The one place the model's forms follow the process's backend; `NoMaD` applies it."""
    return config.for_platform(jax.default_backend(), config.batch_shards)


def dummy_inputs(config: ModelConfig, batch: int = 1) -> tuple[jax.Array, ...]:
    """Zero inputs of the right shapes, for `init` and `eval_shape`."""
    h, w = config.image_size
    return (jnp.zeros((batch, config.num_frames, h, w, 3)), jnp.zeros((batch, h, w, 3)),
            jnp.zeros((batch,), bool), jnp.zeros((batch, config.len_traj_pred, config.action_dim)),
            jnp.zeros((batch,), jnp.int32))


def param_shapes(config: ModelConfig) -> dict:
    """{'params': ShapeDtypeStruct tree} without allocating anything."""
    return jax.eval_shape(lambda: NoMaD(config).init(jax.random.key(0), *dummy_inputs(config)))


def init_variables(config: ModelConfig, seed: int | jax.Array = 0, scheme: str = "torch") -> dict:
    """{'params': NumPy tree} of fresh weights, drawn on the host with NumPy: identical on every process
    of a multi-host job, and free of the ~20 s XLA:CPU compile that `jit(model.init)` costs. `seed` may
    be an int or a JAX key.

    `scheme="torch"`: PyTorch's defaults, as the reference trains from: Conv / Linear / ConvTranspose
    kernels and their biases U(+-1/sqrt(fan_in)) (kaiming_uniform, a=sqrt(5)); attention in_proj
    xavier_uniform, attention biases 0. `"flax"`: Flax's layer defaults, every kernel LeCun normal
    (truncated at 2 sigma, variance 1/fan_in) and every bias 0 (the closed-loop recipe's, docs/deviations.md
    deviation "flax-init"). Norm scales 1, biases 0 in both.
    """
    if scheme not in INIT_SCHEMES:
        raise ValueError(f"init scheme {scheme!r}: must be one of {INIT_SCHEMES}")
    if not isinstance(seed, int):
        seed = int(jax.random.randint(seed, (), 0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    shapes = param_shapes(config)["params"]

    def init(path, leaf):
        names = [p.key for p in path]
        shape, parent, leafname = tuple(leaf.shape), names[-2], names[-1]
        siblings = _node(shapes, names[:-1])
        if "kernel" not in siblings:  # a norm layer
            return (np.ones if leafname == "scale" else np.zeros)(shape, np.float32)
        fan_in = max(int(np.prod(siblings["kernel"].shape[:-1])), 1)
        if scheme == "flax":
            if leafname != "kernel":
                return np.zeros(shape, np.float32)
            return (_truncated_normal(rng, shape) * (1.0 / np.sqrt(fan_in) / _TRUNCATED_STD)).astype(np.float32)
        if "self_attn" in names and leafname == "bias":
            return np.zeros(shape, np.float32)
        if parent == "in_proj":  # torch xavier_uniform on the (3D, D) in_proj_weight
            bound = np.sqrt(6.0 / (shape[0] + shape[1]))
        else:
            bound = 1.0 / np.sqrt(fan_in)
        return rng.uniform(-bound, bound, shape).astype(np.float32)

    return {"params": jax.tree_util.tree_map_with_path(init, shapes)}


# The standard deviation of a unit normal truncated to [-2, 2] (what jax.nn.initializers divides by).
_TRUNCATED_STD = 0.87962566103423978


def _truncated_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    z = rng.standard_normal(shape)
    while (out := np.abs(z) > 2).any():
        z[out] = rng.standard_normal(int(out.sum()))
    return z


def _node(tree: dict, names: list[str]) -> dict:
    for n in names:
        tree = tree[n]
    return tree


def count_params(variables) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(variables))
