"""The inference graphs from an ONNX export, on ONNX Runtime: the robot path without JAX (Jetson).

Reads what `python -m nomad_jax.export --format onnx` writes (export.json: `nomad_jax.artifacts`):

    DIR/encoder.onnx   obs uint8 (1, T, H, W, 3), goals uint8 (M, H, W, 3), goal_mask bool (M,)
                       -> context (M, D), distance (M,)
    DIR/films.onnx     context (1, D) -> films (n, F): every denoising step's FiLM biases
    DIR/step.onnx      x (K, L, 2), films (n, F), step () int32, noise (K, L, 2) -> x_prev (K, L, 2):
                       one reverse step; the sampler is `films`, then `step` for 0 ... n-1 from the
                       initial noise (K fixed at export, `--num-samples`)
    DIR/tokens.onnx    frames uint8 (N, H, W, 3) -> tokens (N, D), one observation token per frame
    DIR/goals.onnx     tokens (1, T, D), current uint8 (1, H, W, 3), goals (M, H, W, 3), goal_mask (M,)
                       -> context (M, D), distance (M,)   [the encoder from the context's tokens]
    DIR/undirected.onnx tokens (1, T, D) -> context (1, D)  [goal hidden, goal encoder skipped]

An export made before the step graphs holds the chain unrolled in one graph instead,
    DIR/sampler.onnx   context (1, D), init_noise (K, L, 2), step_noise (n, K, L, 2) -> actions (K, L, 2)
[K fixed, or dynamic in one older still], and it still runs. With the three token graphs the policy
encodes each camera frame once, as on JAX; an export written before them runs the whole encoder every
tick. Imports numpy and onnxruntime only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nomad_jax.artifacts import read_export
from nomad_jax.config import ModelConfig
from nomad_jax.runtime.interface import GRAPHS, in_format

TOKEN_GRAPHS = ("tokens", "goals", "undirected")  # with them the policy encodes each camera frame once
STEP_GRAPHS = ("films", "step")  # the sampler's reverse chain, its loop run here
UNROLLED = ("sampler",)  # what exports made before the step graphs hold instead: the chain in one graph


def _io(name: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    g = GRAPHS[name]
    return g.input_names, g.outputs


class OnnxGraphs:
    """Same interface as `runtime.graphs.JaxGraphs`, over ONNX Runtime sessions (the encoder and the
    sampler, and the token graphs where the export has them: then `caches_frames`)."""

    weights_version = 0  # an export's weights never change
    guides = False  # no guided sampler graph (`JaxGraphs.sample_guided`)

    def __init__(self, directory: str | Path, providers: list[str] | None = None, meta: dict | None = None):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError("running an ONNX export needs onnxruntime: the robot install "
                              "(pip install 'nomad_jax[robot]'), or onnxruntime-gpu / the JetPack wheel") from e
        directory = Path(directory)
        meta = meta or read_export(directory)
        if "onnx" not in meta["graphs"]:
            raise ValueError(f"{directory} holds a {sorted(meta['graphs'])} export, not ONNX")
        self.config = ModelConfig.from_dict(meta["model"])
        self.num_steps = int(meta["num_steps"])
        opts = ort.SessionOptions()
        opts.log_severity_level = 3  # initializer clean-up warnings are noise
        # No busy-waiting between runs: the two sessions alternate every tick (and share a robot's CPU
        # with other nodes); spinning pools then compete (measured 5-10% slower ticks here).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = list(providers or ["CPUExecutionProvider"])
        missing = [p for p in providers if p not in ort.get_available_providers()]
        if missing:
            raise ValueError(f"ONNX Runtime providers {missing} are not available in this onnxruntime build "
                             f"(available: {', '.join(ort.get_available_providers())})")
        self._sessions = {}
        self.backend = f"onnxruntime_{ort.__version__}_{providers[0].removesuffix('ExecutionProvider').lower()}"
        files = meta["graphs"]["onnx"]
        self.caches_frames = all(name in files for name in TOKEN_GRAPHS)
        self.steps_on_host = all(name in files for name in STEP_GRAPHS)
        wanted = [n for n in in_format("onnx") if n not in TOKEN_GRAPHS or self.caches_frames]
        if not self.steps_on_host:
            wanted = [n for n in wanted if n not in STEP_GRAPHS] + list(UNROLLED)
        for name in wanted:
            path = directory / files[name]
            if not path.is_file():
                raise FileNotFoundError(f"{path} is missing from the export")
            sess = ort.InferenceSession(str(path), opts, providers=providers)
            got = tuple(i.name for i in sess.get_inputs()), tuple(o.name for o in sess.get_outputs())
            if got != _io(name):
                raise ValueError(f"{path}: graph inputs/outputs {got}, expected {_io(name)}")
            self._sessions[name] = sess
        k = self._sessions["step" if self.steps_on_host else "sampler"].get_inputs()[0 if self.steps_on_host else 1]
        self.num_samples = k.shape[0] if isinstance(k.shape[0], int) else None  # the K it draws (None: any)

    def _call(self, name: str, *inputs) -> list[np.ndarray]:
        """Graph file `name` on `inputs` in its argument order, each cast to its dtype (`interface.GRAPHS`)."""
        return self._sessions[name].run(None, GRAPHS[name].feed(inputs))

    def frame_tokens(self, frames: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) -> observation tokens (N, D)."""
        return self._call("tokens", frames)[0]

    def encode_tokens(self, tokens: np.ndarray, current: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        """`encode` from the context's tokens (1, T, D) and its newest frame (1, H, W, 3)."""
        return tuple(self._call("goals", tokens, current, goals, goal_mask))

    def undirected_context(self, tokens: np.ndarray) -> np.ndarray:
        """The goal-hidden context (1, D) from the context's tokens (1, T, D)."""
        return self._call("undirected", tokens)[0]

    def explore_tokens(self, tokens: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        """`explore` from the context's tokens (1, T, D)."""
        return self.sample(self.undirected_context(tokens), init, z)

    def encode(self, obs: np.ndarray, goals: np.ndarray, goal_mask: np.ndarray):
        return tuple(self._call("encoder", obs, goals, goal_mask))

    def sample(self, context, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        if self.num_samples is not None and len(init) != self.num_samples:
            raise ValueError(f"this export's sampler draws {self.num_samples} samples, not {len(init)} "
                             f"(re-export with --num-samples {len(init)})")
        if not self.steps_on_host:
            return self._call("sampler", context, init, z)[0]
        if len(z) != self.num_steps:
            raise ValueError(f"step_noise has {len(z)} steps, this export's sampler runs {self.num_steps}")
        films = self._call("films", context)[0]
        x = np.asarray(init, np.float32)
        for i in range(self.num_steps):
            x = self._call("step", x, films, i, z[i])[0]
        return x

    def explore(self, obs: np.ndarray, init: np.ndarray, z: np.ndarray) -> np.ndarray:
        h, w = self.config.image_size
        c, _ = self.encode(obs, np.zeros((1, h, w, 3), np.uint8), np.ones((1,), bool))
        return self.sample(c, init, z)
