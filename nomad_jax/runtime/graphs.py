"""The inference graphs as plain JAX functions of (params, inputs), one builder per entry of
`runtime.interface.GRAPHS`: what the JAX policy runs and what `nomad_jax.export` writes to ONNX /
StableHLO, so the robot runs exactly the tested computation.

Frames are crop-and-resized uint8 (`data.preprocess.crop_and_resize`); the ImageNet normalisation is
inside the encoder graphs, so an edge runtime only resizes.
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
from nomad_jax.runtime.interface import METHODS, Graph

# Every builder is `(config, num_inference_steps) -> f(params, *inputs)`, the inputs and outputs of its
# entry in `interface.GRAPHS`.


def encoder_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, obs, goals, goal_mask) -> (context, distance); the frames are encoded once for all M goals."""
    model = NoMaD(config)

    def encode(params, obs, goals, goal_mask):
        c = model.apply(params, to_model_input(obs), to_model_input(goals), goal_mask, method=NoMaD.encode_goals)
        return c, model.apply(params, c, method=NoMaD.predict_distance)

    return encode


def undirected_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, obs) -> context (1, D) with the goal hidden; the goal encoder is not run (exploration)."""
    model = NoMaD(config)
    return lambda params, obs: model.apply(params, to_model_input(obs), method=NoMaD.encode_undirected)


# The encoder split at the observation tokens, so a robot encodes each camera frame once.
def tokens_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, frames uint8 (N, H, W, 3)) -> tokens (N, D), one per frame."""
    model = NoMaD(config)
    return lambda params, frames: model.apply(params, to_model_input(frames), method=NoMaD.frame_tokens)


def goals_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, tokens (1, T, D), current uint8 (1, H, W, 3), goals (M, H, W, 3), goal_mask (M,))
    -> (context (M, D), distance (M,)), as `encoder_fn` on the frames the tokens came from."""
    model = NoMaD(config)

    def goals(params, tokens, current, goal_frames, goal_mask):
        c = model.apply(params, tokens, to_model_input(current), to_model_input(goal_frames), goal_mask,
                        method=NoMaD.goals_from_tokens)
        return c, model.apply(params, c, method=NoMaD.predict_distance)

    return goals


def undirected_tokens_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, tokens (1, T, D)) -> context (1, D), as `undirected_fn` on the frames the tokens came from."""
    model = NoMaD(config)
    return lambda params, tokens: model.apply(params, tokens, method=NoMaD.undirected_from_tokens)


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


def explore_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, obs, init_noise, step_noise) -> x_0 from the goal-hidden context (the goal encoder skipped)."""
    undirected, sample = undirected_fn(config), sampler_fn(config, num_inference_steps)
    return lambda params, obs, init, z: sample(params, undirected(params, obs), init, z)


def explore_tokens_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """`explore_fn` from the context's tokens (1, T, D): an exploration tick's second and last call."""
    undirected, sample = undirected_tokens_fn(config), sampler_fn(config, num_inference_steps)
    return lambda params, tokens, init, z: sample(params, undirected(params, tokens), init, z)


# The sampler as two graphs, for runtimes that run the reverse chain's loop on the host (ONNX: one step is
# a graph a tenth the size of the unrolled chain, which converts ~100x faster). `step` run for
# 0 ... S-1 from x = init_noise, with step_noise[i], on `films`' output equals `sampler_fn`.
def _film_biases(model: NoMaD, ts: np.ndarray, params, context):
    return model.apply(params, jnp.asarray(ts), jnp.broadcast_to(context, (len(ts), context.shape[-1])),
                       method=NoMaD.noise_film)


def films_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, context (1, D)) -> (S, F): every step's FiLM biases (`NoMaD.noise_film`), concatenated."""
    model, ts = NoMaD(config), DDPM.of(config).timesteps(num_inference_steps)
    return lambda params, context: jnp.concatenate(_film_biases(model, ts, params, context), axis=-1)


def step_fn(config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """(params, x (K, L, 2), films (S, F), step () int32, noise (K, L, 2)) -> x one reverse step on."""
    model, ddpm = NoMaD(config), DDPM.of(config)
    ts = ddpm.timesteps(num_inference_steps)
    coefs = ddpm.coefficients(ts, "ddpm", 0.0)

    def step(params, x, films_, i, noise):
        widths = [b.shape[-1] for b in jax.eval_shape(functools.partial(_film_biases, model, ts), params,
                                                      jax.ShapeDtypeStruct((1, config.encoding_size), jnp.float32))]
        row, parts, at = films_[i], [], 0
        for w in widths:
            parts.append(row[None, at:at + w])
            at += w
        eps = lambda x, t, f: model.apply(params, x, tuple(f), method=NoMaD.predict_noise_with_film)  # noqa: E731
        return ddpm.reverse_step(eps, x, None, jnp.asarray(coefs)[i], noise, parts)

    return step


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


def build(graph: Graph, config: ModelConfig, num_inference_steps: int | None = None) -> Callable:
    """`graph`'s function of (params, *inputs), from its builder."""
    return globals()[graph.builder](config, num_inference_steps)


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


def _programs(config: ModelConfig, num_inference_steps: int | None, wrap: Callable = lambda f: f) -> dict:
    """method -> `jax.jit` program of (params, *inputs) for every graph of `interface.METHODS`, each
    function `wrap`ped first, the samplers with their compiler options."""
    options = sampler_compiler_options()
    return {method: jax.jit(wrap(build(g, config, num_inference_steps)),
                            compiler_options=options if g.draws_samples else None)
            for method, g in METHODS.items()}


@functools.lru_cache(maxsize=16)
def model_programs(config: ModelConfig, num_inference_steps: int | None = None) -> dict[str, Callable]:
    """`_programs` with the weights an argument, shared by every `JaxGraphs` of the model in the process:
    a second policy of the same model (periodic closed-loop evaluation, a benchmark's episodes, tests)
    reuses the programs compiled for the first instead of tracing and compiling again."""
    return _programs(config, num_inference_steps)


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


def folded_graphs(config: ModelConfig, num_inference_steps: int | None, variables: dict) -> dict[str, Callable]:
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
    shares (`model_programs`). Its methods are `interface.METHODS`.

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
        self.config, self.num_steps = config, num_steps(config, num_inference_steps)
        self.weights_version = 0
        self._load(variables)

    def _load(self, variables: dict) -> None:
        config, n = self.config, self._inference_steps
        if self.fold_weights:
            self.params = None  # inside the programs
            self._programs = folded_graphs(config, n, variables)
        else:
            self.params = jax.device_put(variables)
            self._programs = model_programs(config, n)

    def _run(self, method: str, *inputs):
        return self._programs[method](self.params, *inputs)

    def batched(self, method: str) -> Callable:
        """`method` (e.g. "frame_tokens") over R same-shaped calls at once: every input with a leading R axis,
        the outputs likewise; one device call (a `jax.vmap` of the method's program, compiled per R)."""
        program = self._programs[method]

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
        return np.asarray(self._run("frame_tokens", frames))

    def encode_tokens(self, tokens: np.ndarray, current: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        """`encode` from the context's tokens (1, T, D) and its newest frame (1, H, W, 3)."""
        c, d = self._run("encode_tokens", tokens, current, goals, goal_mask)
        return c, np.asarray(d)

    def undirected_context(self, tokens: np.ndarray):
        """The goal-hidden context (1, D) from the context's tokens (1, T, D); stays on the device."""
        return self._run("undirected_context", tokens)

    def explore_tokens(self, tokens: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`explore` from the context's tokens (1, T, D), in one compiled call."""
        return np.asarray(self._run("explore_tokens", tokens, init, z))

    def encode(self, obs: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        """Contexts stay on the device (they feed `sample`); distances come back as NumPy."""
        c, d = self._run("encode", obs, goals, goal_mask)
        return c, np.asarray(d)

    def sample(self, context, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        return np.asarray(self._run("sample", context, init, z))

    def sample_guided(self, shown, hidden, guidance: float, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`sample` under classifier-free guidance (`guided_sampler_fn`): contexts (1, D) with the goal
        shown and hidden."""
        return np.asarray(self._run("sample_guided", shown, hidden, np.float32(guidance), init, z))

    def explore(self, obs: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The goal-hidden context (the goal encoder skipped), then K samples from it."""
        return np.asarray(self._run("explore", obs, init, z))


class StableHLOGraphs(JaxGraphs):
    """The graphs of a `--format stablehlo` export (`jax.export` modules, weights inside), on JAX: the
    encoder and the sampler; exploration is the encoder on a blank, hidden goal, then the sampler."""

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
        self.config, self.num_steps = ModelConfig.from_dict(meta["model"]), int(meta["num_steps"])
        self.params, self.weights_version = None, 0
        encode = jax.jit(lambda _, *a: tuple(enc.call(*a)))
        sample = jax.jit(lambda _, *a: samp.call(*a)[0], compiler_options=sampler_compiler_options())

        def explore(_, obs, init, z):
            goal = np.zeros((1,) + obs.shape[2:], obs.dtype)
            return sample(None, encode(None, obs, goal, np.ones((1,), bool))[0], init, z)

        self._programs = {"encode": encode, "sample": sample, "explore": explore}
