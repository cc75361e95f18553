"""`jax.export` StableHLO modules (parameters baked in as constants) for JAX/XLA consumers; M and K
symbolic. Checked by deserialising the written bytes and calling them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.runtime.graphs import encoder_fn, sampler_fn


def write(stage: Path, config, variables, specs, num_inference_steps, inputs, log):
    platform = jax.default_backend()  # a StableHLO module runs on the platform it was exported for
    cfg = dataclasses.replace(config.for_platform(platform), encoder_chunk=0)
    params = jax.tree.map(jnp.asarray, variables)
    enc, samp = encoder_fn(cfg), sampler_fn(cfg, num_inference_steps)
    structs = specs.structs()
    graphs = {"encoder": (lambda obs, goals, mask: enc(params, obs, goals, mask), structs["encoder"]),
              "sampler": (lambda ctx, init, z: (samp(params, ctx, init, z),), structs["sampler"])}
    files, got = {}, {}
    for name, (fn, shapes) in graphs.items():
        log(f"exporting the {name} graph as StableHLO for {platform} ...")
        files[name] = f"{name}.stablehlo"
        (stage / files[name]).write_bytes(jax.export.export(jax.jit(fn), platforms=[platform])(*shapes).serialize())
        loaded = jax.export.deserialize((stage / files[name]).read_bytes())
        got[name] = tuple(np.asarray(o) for o in loaded.call(*inputs[name]))
    return files, got, {"platforms": [platform]}
