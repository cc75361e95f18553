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
import functools
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.artifacts import EXPORT_FORMAT
from nomad_jax.runtime.graphs import build
from nomad_jax.runtime.interface import in_format
from nomad_jax.runtime.onnx_graphs import OnnxGraphs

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


def write(stage: Path, config, variables, specs, num_inference_steps, log):
    jax2onnx = _import_jax2onnx()
    cfg = dataclasses.replace(config, depthwise_impl="conv", conv_impl="matmul", encoder_chunk=0)
    params = jax.tree.map(jnp.asarray, variables)
    graphs = in_format("onnx")
    fns = {name: functools.partial(build(g, cfg, num_inference_steps), params) for name, g in graphs.items()}
    context = specs.structs(["films"])["films"][0]
    films_width = jax.eval_shape(fns["films"], context).shape[-1]
    structs = specs.structs(graphs, fixed_samples=True, known={"F": films_width})
    files = {}
    for name, g in graphs.items():
        log(f"converting the {name} graph to ONNX (opset {OPSET}) ...")
        files[name] = f"{name}.onnx"
        jax2onnx.to_onnx(fns[name], structs[name], model_name=f"nomad_{name}", opset=OPSET,
                         input_names=list(g.input_names), output_names=list(g.outputs), return_mode="file",
                         output_path=str(stage / files[name]))
    # The check runs the files just written, through the runtime's own loader.
    loaded = OnnxGraphs(stage, meta={"format": EXPORT_FORMAT, "model": config.to_dict(), "num_steps": specs.num_steps,
                                     "graphs": {"onnx": files}})
    from importlib.metadata import version

    return files, loaded, {
        "opset": OPSET, "jax2onnx": version("jax2onnx"), "onnxruntime": version("onnxruntime"),
        "inputs": _describe(graphs, structs)}


def _describe(graphs, structs) -> dict:
    return {name: {n: [str(d) for d in s.shape] + [str(np.dtype(s.dtype))] for n, s in zip(g.input_names, structs[name])}
            for name, g in graphs.items()}
