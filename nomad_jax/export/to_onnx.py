"""ONNX graphs with jax2onnx, checked on ONNX Runtime.

The sampler is two graphs, `films` (every step's FiLM biases from the context) and `step` (one reverse
step), and the runtime runs the chain's loop on the host (`OnnxGraphs.sample`): jax2onnx's `Loop`
lowering of our `lax.scan` fails ONNX shape inference, and the chain unrolled into one graph (ten U-Net
passes, ~13 500 nodes) took jax2onnx minutes to convert, its bookkeeping growing with the square of a
graph's nodes; one step converts in seconds and runs the same nodes per tick. Its K samples are fixed at
export (`--num-samples`): with K symbolic, jax2onnx computes every reshape's shape at run time, `Shape`
nodes and their `Gather`/`Concat` chains that ONNX Runtime cannot fold (docs/performance.md). Depthwise convolutions are
exported as grouped `Conv` (what ONNX Runtime and TensorRT have kernels for) rather than the CPU-tuned
shifted multiply-adds; the check against JAX covers that switch. jax2onnx pins an older
orbax-checkpoint in its metadata but never imports it, so it is installed without its dependencies
(docs/runtime.md).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.artifacts import EXPORT_FORMAT
from nomad_jax.export.common import run_graphs
from nomad_jax.runtime.graphs import encoder_fn, sampler_step_fns, token_fns
from nomad_jax.runtime.onnx_graphs import FILE_IO, OnnxGraphs

OPSET = 18  # Mish and GroupNorm lower cleanly from 18 on


def _import_jax2onnx():
    for name in ("jax2onnx", "onnx_ir"):  # plugin discovery and per-node conversion chatter
        logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        import jax2onnx
        import onnx  # noqa: F401
    except ImportError as e:
        raise ImportError("ONNX export needs the export extra: pip install -e '.[export]' && "
                          "pip install --no-deps jax2onnx==0.17.1 (see docs/runtime.md)") from e
    return jax2onnx


def write(stage: Path, config, variables, specs, num_inference_steps, inputs, log):
    jax2onnx = _import_jax2onnx()
    cfg = dataclasses.replace(config, depthwise_impl="conv", conv_impl="matmul", encoder_chunk=0)
    params = jax.tree.map(jnp.asarray, variables)
    enc, (films, step) = encoder_fn(cfg), sampler_step_fns(cfg, num_inference_steps)
    tokens, goals, undirected = token_fns(cfg)
    fns = {"encoder": lambda obs, goal_frames, mask: enc(params, obs, goal_frames, mask),
           "films": lambda ctx: films(params, ctx),
           "step": lambda x, f, i, z: step(params, x, f, i, z),
           "tokens": lambda frames: tokens(params, frames),
           "goals": lambda tk, current, goal_frames, mask: goals(params, tk, current, goal_frames, mask),
           "undirected": lambda tk: undirected(params, tk)}
    structs = specs.structs(fixed_samples=True)
    context, act, _ = structs.pop("sampler")
    f = jax.eval_shape(fns["films"], context)
    structs.update(films=[context], step=[act, f, jax.ShapeDtypeStruct((), jnp.int32), act])
    graphs = {name: (fn, FILE_IO[name], structs[name]) for name, fn in fns.items()}
    files = {}
    for name, (fn, (ins, outs), shapes) in graphs.items():
        log(f"converting the {name} graph to ONNX (opset {OPSET}) ...")
        files[name] = f"{name}.onnx"
        jax2onnx.to_onnx(fn, shapes, model_name=f"nomad_{name}", opset=OPSET, input_names=list(ins),
                         output_names=list(outs), return_mode="file", output_path=str(stage / files[name]))
    # The check runs the files just written, through the runtime's own loader.
    g = OnnxGraphs(stage, meta={"format": EXPORT_FORMAT, "model": config.to_dict(), "num_steps": specs.num_steps,
                                "graphs": {"onnx": files}})
    from importlib.metadata import version

    return files, run_graphs(g, inputs), {
        "opset": OPSET, "jax2onnx": version("jax2onnx"), "onnxruntime": version("onnxruntime"),
        "inputs": _describe(graphs)}


def _describe(graphs) -> dict:
    return {name: {n: [str(d) for d in s.shape] + [str(np.dtype(s.dtype))] for n, s in zip(io[0], shapes)}
            for name, (_, io, shapes) in graphs.items()}
