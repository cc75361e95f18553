"""What every format shares: the graphs' input specs, seeded check inputs, the JAX reference outputs,
the check, and writing `export.json` next to the graphs (into a staging directory moved into place
only once the check passed, so a failed export leaves nothing that looks usable)."""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from nomad_jax import __version__, digests, staging
from nomad_jax.artifacts import EXPORT_FORMAT, load_deployable, write_export_json
from nomad_jax.config import ModelConfig
from nomad_jax.paths import absolute
from nomad_jax.runtime.controller import NUM_SAMPLES
from nomad_jax.runtime.graphs import JaxGraphs, num_steps
from nomad_jax.runtime.interface import FREE, GRAPHS, as_outputs, shape, sizes
from nomad_jax.staging import check_output

TOLERANCE = 1e-4
# The graphs an export is checked on, each run by its method on JAX and on the written files: those a
# format writes that a runtime calls (ONNX's step graphs are checked as the sampler they make up).
CHECKED = tuple(n for n, g in GRAPHS.items() if g.method and g.formats)


CHECK_SIZES = {"N": 4, "M": 3}  # the check's frames and goal candidates; its K is the export's


@dataclasses.dataclass(frozen=True)
class Specs:
    """Shapes of the graphs (`interface.GRAPHS`): M goal candidates and N frames are dynamic, K samples
    too unless fixed."""

    config: ModelConfig
    num_samples: int
    num_steps: int

    def structs(self, graphs, fixed_samples: bool = False, known: dict | None = None) -> dict[str, list]:
        """`jax.ShapeDtypeStruct`s of the inputs of `graphs` (names), M and N symbolic, and K too unless
        `fixed_samples` (then `num_samples`); `known`: sizes the registry leaves open (F)."""
        import jax.numpy as jnp

        symbols = dict(zip(FREE, jax.export.symbolic_shape(", ".join(FREE))))
        fixed = sizes(self.config, self.num_steps, self.num_samples if fixed_samples else None)
        dims = {**symbols, **fixed, **(known or {})}
        return {name: [jax.ShapeDtypeStruct(shape(s, dims), jnp.dtype(dtype)) for _, dtype, s in GRAPHS[name].inputs]
                for name in graphs}

    def check_inputs(self, seed: int = 0) -> dict[str, tuple[np.ndarray, ...]]:
        """Seeded inputs of every graph a runtime runs by name (`CHECKED`): uint8 pixels, standard normal
        floats, a goal mask with its last goal hidden (both branches checked)."""
        rng = np.random.default_rng(seed)
        dims = {**CHECK_SIZES, **sizes(self.config, self.num_steps, self.num_samples)}

        def draw(dtype: str, template: tuple) -> np.ndarray:
            s = shape(template, dims)
            if dtype == "uint8":
                return rng.integers(0, 256, s, np.uint8)
            if dtype == "bool":
                return np.arange(s[0]) == s[0] - 1
            return rng.standard_normal(s).astype(dtype)

        return {name: tuple(draw(dtype, s) for _, dtype, s in GRAPHS[name].inputs) for name in CHECKED}


def run_graphs(g, inputs: dict, names=CHECKED) -> dict[str, tuple[np.ndarray, ...]]:
    """Every graph in `names` of `g` (`JaxGraphs`, `OnnxGraphs`: the same interface) on its check inputs,
    as NumPy outputs in `interface.GRAPHS` order."""
    out = {}
    for name in names:
        result = getattr(g, GRAPHS[name].method)(*inputs[name])
        out[name] = tuple(np.asarray(r) for r in as_outputs(result))
    return out


def checked(graphs) -> tuple[str, ...]:
    """The graphs of `CHECKED` that `graphs` runs: the token graphs only where it encodes from tokens."""
    return tuple(n for n in CHECKED if graphs.caches_frames or "tokens" not in GRAPHS[n].input_names + GRAPHS[n].outputs)


def reference_outputs(config: ModelConfig, variables: dict, num_inference_steps: int | None,
                      inputs: dict) -> dict[str, tuple[np.ndarray, ...]]:
    """What the JAX policy computes on the check inputs."""
    return run_graphs(JaxGraphs(config, variables, num_inference_steps), inputs)


def max_errors(got: dict, want: dict) -> dict[str, float]:
    """Max abs error of every output of the graphs a format wrote (`got`) against JAX (`want`)."""
    return {f"{graph}.{n}": float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
            for graph in got for n, a, b in zip(GRAPHS[graph].outputs, got[graph], want[graph])}


def export_model(checkpoint: str | Path, out: str | Path, fmt: str = "onnx", *, num_samples: int = NUM_SAMPLES,
                 num_inference_steps: int | None = None, overwrite: bool = False, tolerance: float = TOLERANCE,
                 log=print) -> dict:
    """Exports CHECKPOINT (ours, a training workdir, or one converted from nomad.pth) to OUT; returns the
    `export.json` contents, whose "check" holds the max abs error of every output against JAX."""
    out = check_output(out, flag="--out", inputs=(checkpoint,), overwrite=overwrite)
    config, variables, norm, deployment = load_deployable(checkpoint)
    specs = Specs(config, num_samples, num_steps(config, num_inference_steps))
    inputs = specs.check_inputs()
    want = reference_outputs(config, variables, num_inference_steps, inputs)
    stage = staging.new(out)  # fresh, this writer's own: never a directory a user made
    t = time.perf_counter()
    if fmt == "onnx":
        from nomad_jax.export import to_onnx as writer
    elif fmt == "stablehlo":
        from nomad_jax.export import to_stablehlo as writer
    else:
        raise ValueError(f"unknown export format {fmt!r}; choose onnx or stablehlo")
    try:
        files, loaded, extra = writer.write(stage, config, variables, specs, num_inference_steps, log)
        got = run_graphs(loaded, inputs, checked(loaded))
    except OSError as e:  # a full or failing disk: nothing half-written is left, nothing at OUT is touched
        shutil.rmtree(stage, ignore_errors=True)
        raise ValueError(f"--out {out}: writing the export failed ({e.strerror or e}: {e.filename or stage}); "
                         f"nothing was written to {out}") from None
    errors = max_errors(got, want)
    meta = {"format": EXPORT_FORMAT, "model": config.to_dict(), "normalization": norm.to_dict(),
            "deployment": deployment.to_dict(), "num_steps": specs.num_steps,
            "num_inference_steps": num_inference_steps,
            "num_samples": num_samples, "graphs": {fmt: files}, "source": str(absolute(checkpoint)),
            "check": {"max_abs_error": errors, "tolerance": tolerance, "passed": max(errors.values()) <= tolerance},
            "export_s": round(time.perf_counter() - t, 1), "nomad_jax": __version__, "jax": jax.__version__, **extra}
    write_export_json(stage, meta)
    digests.record(stage)
    if not meta["check"]["passed"]:
        raise RuntimeError(f"exported graphs disagree with JAX beyond {tolerance}: {errors}; "
                           f"the failed export is kept in {stage} for inspection (the next export to {out} "
                           "removes it)")
    staging.publish(stage, out)
    return meta

