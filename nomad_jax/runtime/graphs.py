"""The two inference graphs, as plain JAX functions of (params, inputs): what the JAX policy runs and
what `nomad_jax.export` writes to ONNX / StableHLO, so the robot runs exactly the tested computation.

    encoder: obs uint8 (1, T, H, W, 3), goals uint8 (M, H, W, 3), goal_mask bool (M,)
             -> context (M, D), distance (M,)    [goal_mask=True hides the goal: exploration]
    sampler: context (1, D), init_noise (K, L, 2), step_noise (n, K, L, 2) -> normalised deltas (K, L, 2)

Frames are crop-and-resized uint8 (`data.preprocess.crop_and_resize`); the ImageNet normalisation is
inside the encoder graph, so an edge runtime only resizes.
"""

from __future__ import annotations

import collections
import functools
import hashlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.config import ModelConfig
from nomad_jax.data.preprocess import to_model_input
from nomad_jax.diffusion import DDPM
from nomad_jax.models.nomad import NoMaD


def encoder_fn(config: ModelConfig) -> Callable:
    """(params, obs, goals, goal_mask) -> (context, distance); the frames are encoded once for all M goals."""
    model = NoMaD(config)

    def encode(params, obs, goals, goal_mask):
        c = model.apply(params, to_model_input(obs), to_model_input(goals), goal_mask, method=NoMaD.encode_goals)
        return c, model.apply(params, c, method=NoMaD.predict_distance)

    return encode


def undirected_fn(config: ModelConfig) -> Callable:
    """(params, obs) -> context (1, D) with the goal hidden; the goal encoder is not run (exploration)."""
    model = NoMaD(config)
    return lambda params, obs: model.apply(params, to_model_input(obs), method=NoMaD.encode_undirected)


def token_fns(config: ModelConfig) -> tuple[Callable, Callable, Callable]:
    """The encoder split at the observation tokens, so a robot encodes each camera frame once:
    tokens(params, frames uint8 (N, H, W, 3)) -> (N, D), one per frame;
    goals(params, tokens (1, T, D), current uint8 (1, H, W, 3), goals (M, H, W, 3), goal_mask (M,))
        -> (context (M, D), distance (M,)), as `encoder_fn` on the frames the tokens came from;
    undirected(params, tokens (1, T, D)) -> context (1, D), as `undirected_fn`."""
    model = NoMaD(config)

    def goals(params, tokens, current, goal_frames, goal_mask):
        c = model.apply(params, tokens, to_model_input(current), to_model_input(goal_frames), goal_mask,
                        method=NoMaD.goals_from_tokens)
        return c, model.apply(params, c, method=NoMaD.predict_distance)

    return (lambda params, frames: model.apply(params, to_model_input(frames), method=NoMaD.frame_tokens), goals,
            lambda params, tokens: model.apply(params, tokens, method=NoMaD.undirected_from_tokens))


def sampler_fn(config: ModelConfig, num_inference_steps: int | None = None, unroll: bool = False) -> Callable:
    """(params, context (1, D), init_noise, step_noise) -> x_0: the reverse chain for K samples of one context."""
    model, ddpm = NoMaD(config), DDPM.of(config)

    ts = ddpm.timesteps(num_inference_steps)

    def sample(params, context, init_noise, step_noise):
        # The condition's biases for every step at once (one row per step): they do not depend on x_t.
        films = model.apply(params, jnp.asarray(ts), jnp.broadcast_to(context, (len(ts), context.shape[-1])),
                            method=NoMaD.noise_film)
        eps = lambda x, t, f: model.apply(params, x, tuple(b[None] for b in f),  # noqa: E731
                                          method=NoMaD.predict_noise_with_film)
        return ddpm.sample(eps, init_noise, step_noise, num_inference_steps=num_inference_steps, unroll=unroll,
                           step_inputs=films)

    return sample


def sampler_step_fns(config: ModelConfig, num_inference_steps: int | None = None) -> tuple[Callable, Callable]:
    """The sampler as two graphs, for runtimes that run the reverse chain's loop on the host (ONNX: one
    step is a graph a tenth the size of the unrolled chain, which converts ~100x faster):
    films(params, context (1, D)) -> (n, F): every step's FiLM biases (`NoMaD.noise_film`), concatenated;
    step(params, x (K, L, 2), films (n, F), step () int32, noise (K, L, 2)) -> x one reverse step on.
    `step` run for 0 ... n-1 from x = init_noise, with step_noise[i], equals `sampler_fn`."""
    model, ddpm = NoMaD(config), DDPM.of(config)
    ts = ddpm.timesteps(num_inference_steps)
    coefs = ddpm.coefficients(ts, "ddpm", 0.0)

    def biases(params, context):
        return model.apply(params, jnp.asarray(ts), jnp.broadcast_to(context, (len(ts), context.shape[-1])),
                           method=NoMaD.noise_film)

    def films(params, context):
        return jnp.concatenate(biases(params, context), axis=-1)

    def step(params, x, films_, i, noise):
        widths = [b.shape[-1] for b in jax.eval_shape(biases, params, jax.ShapeDtypeStruct(
            (1, config.encoding_size), jnp.float32))]
        row, parts, at = films_[i], [], 0
        for w in widths:
            parts.append(row[None, at:at + w])
            at += w
        eps = lambda x, t, f: model.apply(params, x, tuple(f), method=NoMaD.predict_noise_with_film)  # noqa: E731
        return ddpm.reverse_step(eps, x, None, jnp.asarray(coefs)[i], noise, parts)

    return films, step


def guided_sampler_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, shown (1, D), hidden (1, D), guidance (), init_noise (K, L, 2), step_noise) -> x_0 under
    classifier-free guidance: each step's noise estimate is eps_hidden + guidance * (eps_shown - eps_hidden),
    from the goal-shown and goal-hidden contexts of one observation (goal masking trains both). guidance 1
    is `sampler_fn` on `shown`; above 1 the samples follow the goal more than the data's average does."""
    model, ddpm = NoMaD(config), DDPM.of(config)
    ts = ddpm.timesteps(num_inference_steps)

    def sample(params, shown, hidden, guidance, init_noise, step_noise):
        n, k = len(ts), init_noise.shape[0]
        both = jnp.concatenate([shown, hidden])
        films = model.apply(params, jnp.asarray(np.tile(ts, 2)), jnp.repeat(both, n, axis=0), method=NoMaD.noise_film)
        films = tuple(b.reshape(2, n, -1).swapaxes(0, 1) for b in films)  # (n, 2, C): step, then context

        def eps(x, t, f):  # one U-Net pass over both halves: 2K rows
            e = model.apply(params, jnp.concatenate([x, x]), tuple(jnp.repeat(b, k, axis=0) for b in f),
                            method=NoMaD.predict_noise_with_film)
            return e[k:] + guidance * (e[:k] - e[k:])

        return ddpm.sample(eps, init_noise, step_noise, num_inference_steps=num_inference_steps, step_inputs=films)

    return sample


def num_steps(config: ModelConfig, num_inference_steps: int | None = None) -> int:
    return len(DDPM.of(config).timesteps(num_inference_steps))


# XLA:CPU's YNNPACK fusions speed up the encoders' convolutions but slow down the sampler's small
# matmuls (K x L = 64 rows): 46 -> 34 ms for the `nomad` sampler (docs/performance.md).
_CPU_SAMPLER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.lru_cache(maxsize=1)
def sampler_compiler_options() -> dict | None:
    """XLA options the sampler is compiled with: YNNPACK off on CPU where this XLA has the option."""
    if jax.default_backend() != "cpu":
        return None
    try:
        jax.jit(lambda x: x + 1, compiler_options=_CPU_SAMPLER_OPTIONS).lower(1.0).compile()
    except (ValueError, RuntimeError):  # an XLA without the option
        return None
    return _CPU_SAMPLER_OPTIONS


def jit_graphs(enc: Callable, samp: Callable, undirected: Callable | None = None) -> tuple[Callable, Callable, Callable]:
    """`jax.jit` of the encoder and the sampler, and `explore(params, obs, init, z)`: the goal-hidden
    context (`undirected(params, obs)`, by default the encoder on a blank goal), then the samples; two
    compiled calls, since the sampler is compiled with its own options."""

    def blank_goal(params, obs):
        goal = jnp.zeros((1,) + obs.shape[2:], obs.dtype)
        return enc(params, obs, goal, jnp.ones((1,), bool))[0]

    context, sample = jax.jit(undirected or blank_goal), jax.jit(samp, compiler_options=sampler_compiler_options())
    return jax.jit(enc), sample, lambda params, obs, init, z: sample(params, context(params, obs), init, z)


def _programs(config: ModelConfig, num_inference_steps: int | None, wrap: Callable = lambda f: f) -> tuple:
    """(encode, sample, explore, tokens, goals_from_tokens, undirected_from_tokens, guided,
    explore_from_tokens): every graph a `JaxGraphs` runs, each function `wrap`ped before `jax.jit`, the
    samplers with their compiler options. `explore_from_tokens(params, tokens, init, z)` is the
    goal-hidden context and the samples in one program: an exploration tick's second and last call."""
    n, options = num_inference_steps, sampler_compiler_options()
    samp = sampler_fn(config, n)
    graphs = jit_graphs(*(wrap(f) for f in (encoder_fn(config), samp, undirected_fn(config))))
    token_graphs = token_fns(config)
    tokens = tuple(jax.jit(wrap(f)) for f in token_graphs)
    guided = jax.jit(wrap(guided_sampler_fn(config, n)), compiler_options=options)
    undirected = token_graphs[2]
    explore = jax.jit(wrap(lambda params, toks, init, z: samp(params, undirected(params, toks), init, z)),
                      compiler_options=options)
    return graphs + tokens + (guided, explore)


@functools.lru_cache(maxsize=16)
def model_programs(config: ModelConfig, num_inference_steps: int | None = None) -> tuple[Callable, ...]:
    """`_programs` with the weights an argument, shared by every `JaxGraphs` of the model in the process:
    a second policy of the same model (periodic closed-loop evaluation, a benchmark's episodes, tests)
    reuses the programs compiled for the first instead of tracing and compiling again."""
    return _programs(config, num_inference_steps)


def model_graphs(config: ModelConfig, num_inference_steps: int | None = None) -> tuple[Callable, Callable, Callable]:
    """(encode, sample, explore) of `model_programs`."""
    return model_programs(config, num_inference_steps)[:3]


def fold_weights_default() -> bool:
    """Whether `JaxGraphs` compiles the weights in: on CPU, where it pays (docs/performance.md)."""
    return jax.default_backend() == "cpu"


def _folded(fn: Callable, params) -> Callable:
    """`fn(params, *inputs)` as `g(_, *inputs)` with `params` closed over, so `jax.jit` compiles them in as
    constants: XLA:CPU then lays the weights out for its kernels once, at compile time, instead of in
    every call (the `nomad` sampler 20 against 36 ms, a frame's token 8.6 against 15 ms)."""
    return lambda _, *inputs: fn(params, *inputs)


def weights_digest(variables) -> str:
    """A fingerprint of a weights tree: its paths, dtypes, shapes and bytes."""
    h = hashlib.blake2b(digest_size=16)
    for path, leaf in jax.tree_util.tree_leaves_with_path(variables):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape};".encode())
        h.update(a.data)
    return h.hexdigest()


_FOLDED: collections.OrderedDict = collections.OrderedDict()
_FOLDED_KEPT = 4  # sets of programs with compiled-in weights kept in the process, the newest


def folded_graphs(config: ModelConfig, num_inference_steps: int | None, variables: dict) -> tuple[Callable, ...]:
    """`_programs` with `variables` compiled in, shared by every `JaxGraphs` of the same model and weights in
    the process (a benchmark's policies, tests), as `model_programs` is where the weights are an argument."""
    key = (config, num_inference_steps, weights_digest(variables))
    if key not in _FOLDED:
        params = jax.device_put(variables)
        _FOLDED[key] = _programs(config, num_inference_steps, lambda f: _folded(f, params))
        while len(_FOLDED) > _FOLDED_KEPT:
            _FOLDED.popitem(last=False)
    _FOLDED.move_to_end(key)
    return _FOLDED[key]


class JaxGraphs:
    """The graphs compiled with `jax.jit` (once per input shape), the weights either compiled in
    (`fold_weights`, the default on CPU: programs per model and weights, `folded_graphs`, so `update`
    to new weights compiles again) or device-resident arguments of programs every instance of the model
    shares (`model_programs`).

    `caches_frames`: the policy may keep each camera frame's observation token (`frame_tokens`) and run
    the tick from tokens (`encode_tokens`, `explore_tokens`); `weights_version` changes with the weights,
    which makes kept tokens stale."""

    caches_frames = True
    num_samples = None  # any K (an ONNX export's sampler has its K fixed)
    guides = True  # has `sample_guided` (classifier-free guidance)
    batches = True  # has `batched` (the policy server's batches of several robots' calls)

    def __init__(self, config: ModelConfig, variables: dict, num_inference_steps: int | None = None,
                 fold_weights: bool | None = None):
        self.fold_weights = fold_weights_default() if fold_weights is None else bool(fold_weights)
        self._inference_steps = num_inference_steps
        self._setup(config, num_steps(config, num_inference_steps), None, None)
        self._load(variables)

    def _setup(self, config: ModelConfig, n_steps: int, params, graphs: tuple[Callable, Callable, Callable] | None):
        self.config, self.num_steps, self.params = config, n_steps, params
        if graphs is not None:
            self._encode, self._sample, self._explore = graphs
        self.weights_version = 0

    def _load(self, variables: dict) -> None:
        config, n = self.config, self._inference_steps
        if self.fold_weights:
            self.params = None  # inside the programs
            graphs = folded_graphs(config, n, variables)
        else:
            self.params = jax.device_put(variables)
            graphs = model_programs(config, n)
        (self._encode, self._sample, self._explore, self._tokens, self._goals_from_tokens,
         self._undirected_from_tokens, self._guided, self._explore_from_tokens) = graphs

    def batched(self, method: str) -> Callable:
        """`method` (e.g. "frame_tokens") over R same-shaped calls at once: every input with a leading R axis,
        the outputs likewise; one device call (a `jax.vmap` of the method's program, compiled per R)."""
        programs = {"frame_tokens": self._tokens, "encode_tokens": self._goals_from_tokens,
                    "undirected_context": self._undirected_from_tokens, "explore_tokens": self._explore_from_tokens,
                    "encode": self._encode, "sample": self._sample, "sample_guided": self._guided,
                    "explore": self._explore}
        program = programs[method]

        def stacked_call(*stacked):
            # vmap of the compiled program itself: the batched one keeps its compiler options
            return jax.vmap(program, in_axes=(None,) + (0,) * len(stacked))(self.params, *stacked)

        return stacked_call

    @property
    def backend(self) -> str:
        """What runs the graphs, for reports: JAX and its platform."""
        return f"jax_{jax.__version__}_{jax.default_backend()}"

    def update(self, variables: dict) -> None:
        """New weights of the same model (e.g. evaluation during training): the shared programs kept, or
        with the weights compiled in, programs compiled for them on their first calls."""
        self._load(variables)
        self.weights_version += 1

    def frame_tokens(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) -> observation tokens (N, D)."""
        return np.asarray(self._tokens(self.params, frames))

    def encode_tokens(self, tokens: np.ndarray, current: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        """`encode` from the context's tokens (1, T, D) and its newest frame (1, H, W, 3)."""
        c, d = self._goals_from_tokens(self.params, tokens, current, goals, goal_mask)
        return c, np.asarray(d)

    def undirected_context(self, tokens: np.ndarray):
        """The goal-hidden context (1, D) from the context's tokens (1, T, D); stays on the device."""
        return self._undirected_from_tokens(self.params, tokens)

    def explore_tokens(self, tokens: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`explore` from the context's tokens (1, T, D), in one compiled call."""
        return np.asarray(self._explore_from_tokens(self.params, tokens, init, z))

    def encode(self, obs: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        """Contexts stay on the device (they feed `sample`); distances come back as NumPy."""
        c, d = self._encode(self.params, obs, goals, goal_mask)
        return c, np.asarray(d)

    def sample(self, context, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        return np.asarray(self._sample(self.params, context, init, z))

    def sample_guided(self, shown, hidden, guidance: float, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`sample` under classifier-free guidance (`guided_sampler_fn`): contexts (1, D) with the goal
        shown and hidden."""
        return np.asarray(self._guided(self.params, shown, hidden, np.float32(guidance), init, z))

    def explore(self, obs: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The goal-hidden context (the goal encoder skipped), then K samples from it."""
        return np.asarray(self._explore(self.params, obs, init, z))


class StableHLOGraphs(JaxGraphs):
    """The graphs of a `--format stablehlo` export (`jax.export` modules, weights inside), on JAX."""

    caches_frames = False  # the export holds the whole encoder only
    guides = False
    batches = False  # its modules are called one request at a time

    @property
    def backend(self) -> str:
        return f"jax_{jax.__version__}_{jax.default_backend()}_stablehlo_export"

    def __init__(self, directory, meta: dict):
        from pathlib import Path

        files = meta["graphs"]["stablehlo"]
        enc, samp = (jax.export.deserialize((Path(directory) / files[k]).read_bytes()) for k in ("encoder", "sampler"))
        self._setup(ModelConfig.from_dict(meta["model"]), int(meta["num_steps"]), None,
                    jit_graphs(lambda _, *a: tuple(enc.call(*a)), lambda _, *a: samp.call(*a)[0]))
