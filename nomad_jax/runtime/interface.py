"""The inference graphs, one table: each graph's name, the graphs' method that runs it, its inputs (dtype
and shape in the model's sizes), its outputs, the function of `runtime.graphs` that builds it and the
export formats that write it as a file.

Read by the JAX graphs (`runtime.graphs.JaxGraphs`), ONNX Runtime (`runtime.onnx_graphs`), both exporters
and their check (`export`), the policy server and its client (`serving`, `runtime.remote`). Python and
NumPy only: the robot install (no JAX) reads it too.

Sizes in shapes: T frames (context_size + 1), H x W the image, D the encoding width, L the horizon, A the
action dimensions, S the denoising steps, F every step's FiLM biases; free: N frames, M goals, K samples
(K fixed where an export fixed it). `goal_mask=True` hides the goal (exploration).
"""

from __future__ import annotations

import dataclasses

import numpy as np

FREE = ("N", "M", "K")  # sizes a call chooses


@dataclasses.dataclass(frozen=True)
class Graph:
    name: str  # its file in an export (`<name>.onnx`), its entry in the export check
    method: str | None  # the graphs' method that runs it; None: a part only an export holds (the sampler's steps)
    inputs: tuple[tuple[str, str, tuple], ...]  # (name, dtype, shape), in argument order
    outputs: tuple[str, ...]
    builder: str  # `runtime.graphs.<builder>(config, num_inference_steps) -> f(params, *inputs)`
    formats: tuple[str, ...] = ()  # export formats that write it

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(n for n, _, _ in self.inputs)

    @property
    def draws_samples(self) -> bool:
        """Runs the reverse diffusion chain (compiled with the sampler's options)."""
        return "step_noise" in self.input_names

    def feed(self, inputs) -> dict[str, np.ndarray]:
        """`inputs` in argument order, by input name, each as its dtype."""
        return {n: np.asarray(a, dtype) for (n, dtype, _), a in zip(self.inputs, inputs)}


def as_outputs(result) -> tuple:
    """A graph's result as the tuple of its outputs, however many it has."""
    return result if isinstance(result, tuple) else (result,)


_OBS = ("obs", "uint8", (1, "T", "H", "W", 3))
_GOALS = (("goals", "uint8", ("M", "H", "W", 3)), ("goal_mask", "bool", ("M",)))
_TOKENS = ("tokens", "float32", (1, "T", "D"))
_NOISE = (("init_noise", "float32", ("K", "L", "A")), ("step_noise", "float32", ("S", "K", "L", "A")))
_CONTEXT = ("context", "float32", (1, "D"))

GRAPHS = {g.name: g for g in (
    Graph("encoder", "encode", (_OBS, *_GOALS), ("context", "distance"), "encoder_fn", ("onnx", "stablehlo")),
    # An ONNX export holds the sampler as `films` and `step`, its loop run on the host (`export.to_onnx`).
    Graph("sampler", "sample", (_CONTEXT, *_NOISE), ("actions",), "sampler_fn", ("stablehlo",)),
    Graph("tokens", "frame_tokens", (("frames", "uint8", ("N", "H", "W", 3)),), ("tokens",), "tokens_fn", ("onnx",)),
    Graph("goals", "encode_tokens", (_TOKENS, ("current", "uint8", (1, "H", "W", 3)), *_GOALS),
          ("context", "distance"), "goals_fn", ("onnx",)),
    Graph("undirected", "undirected_context", (_TOKENS,), ("context",), "undirected_tokens_fn", ("onnx",)),
    Graph("films", None, (_CONTEXT,), ("films",), "films_fn", ("onnx",)),
    Graph("step", None, (("x", "float32", ("K", "L", "A")), ("films", "float32", ("S", "F")),
                         ("step", "int32", ()), ("noise", "float32", ("K", "L", "A"))), ("x_prev",), "step_fn",
          ("onnx",)),
    Graph("explore_tokens", "explore_tokens", (_TOKENS, *_NOISE), ("actions",), "explore_tokens_fn"),
    Graph("explore", "explore", (_OBS, *_NOISE), ("actions",), "explore_fn"),
    Graph("guided", "sample_guided", (("shown", "float32", (1, "D")), ("hidden", "float32", (1, "D")),
                                      ("guidance", "float32", ()), *_NOISE), ("actions",), "guided_sampler_fn"),
)}
METHODS = {g.method: g for g in GRAPHS.values() if g.method}  # what a policy calls, and a server serves


def in_format(fmt: str) -> dict[str, Graph]:
    """The graphs an export of format `fmt` writes, by name."""
    return {n: g for n, g in GRAPHS.items() if fmt in g.formats}


def sizes(config, num_steps: int, num_samples: int | None = None) -> dict:
    """The fixed sizes of `config`'s graphs (`num_samples` None: K stays free)."""
    h, w = config.image_size
    out = {"T": config.num_frames, "H": h, "W": w, "D": config.encoding_size, "L": config.len_traj_pred,
           "A": config.action_dim, "S": num_steps}
    return out if num_samples is None else {**out, "K": num_samples}


def shape(template: tuple, known: dict) -> tuple:
    """`template` with the sizes in `known` filled in; a size not known is left None."""
    return tuple(known.get(d) if isinstance(d, str) else d for d in template)
