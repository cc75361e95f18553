"""`jax.export` StableHLO modules (parameters baked in as constants) for JAX/XLA consumers; M and K
symbolic. Checked by loading the written files as the runtime does (`runtime.graphs.StableHLOGraphs`)."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from nomad_jax.runtime.graphs import StableHLOGraphs, build
from nomad_jax.runtime.interface import as_outputs, in_format


def write(stage: Path, config, variables, specs, num_inference_steps, log):
    platform = jax.default_backend()  # a StableHLO module runs on the platform it was exported for
    cfg = dataclasses.replace(config.for_platform(platform), encoder_chunk=0)
    params = jax.tree.map(jnp.asarray, variables)
    graphs = in_format("stablehlo")
    structs = specs.structs(graphs)
    files = {}
    for name, g in graphs.items():
        log(f"exporting the {name} graph as StableHLO for {platform} ...")
        fn = functools.partial(build(g, cfg, num_inference_steps), params)
        files[name] = f"{name}.stablehlo"
        # a tuple of outputs, however many: `StableHLOGraphs` unpacks them by position
        module = jax.export.export(jax.jit(lambda *a, fn=fn: as_outputs(fn(*a))), platforms=[platform])(*structs[name])
        (stage / files[name]).write_bytes(module.serialize())
    # The check runs the files just written, through the runtime's own loader.
    loaded = StableHLOGraphs(stage, {"model": config.to_dict(), "num_steps": specs.num_steps,
                                     "graphs": {"stablehlo": files}})
    return files, loaded, {"platforms": [platform]}

