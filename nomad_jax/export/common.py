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
from nomad_jax.runtime.onnx_graphs import GRAPH_IO
from nomad_jax.staging import check_output

TOLERANCE = 1e-4


@dataclasses.dataclass(frozen=True)
class Specs:
    """Shapes of the graphs: M goal candidates and N frames are dynamic, K samples too unless fixed."""

    config: ModelConfig
    num_samples: int
    num_steps: int

    def structs(self, fixed_samples: bool = False) -> dict[str, list[jax.ShapeDtypeStruct]]:
        """The graphs' input specs, with M and N symbolic, and K too unless `fixed_samples` (then
        `num_samples`)."""
        import jax.numpy as jnp

        c, (h, w) = self.config, self.config.image_size
        m_dim, k_dim, n_dim = jax.export.symbolic_shape("M, K, N")
        act = (self.num_samples if fixed_samples else k_dim, c.len_traj_pred, c.action_dim)
        frame, goals = jax.ShapeDtypeStruct((1, h, w, 3), jnp.uint8), jax.ShapeDtypeStruct((m_dim, h, w, 3), jnp.uint8)
        tokens = jax.ShapeDtypeStruct((1, c.num_frames, c.encoding_size), jnp.float32)
        mask = jax.ShapeDtypeStruct((m_dim,), jnp.bool_)
        return {"encoder": [jax.ShapeDtypeStruct((1, c.num_frames, h, w, 3), jnp.uint8), goals, mask],
                "sampler": [jax.ShapeDtypeStruct((1, c.encoding_size), jnp.float32),
                            jax.ShapeDtypeStruct(act, jnp.float32),
                            jax.ShapeDtypeStruct((self.num_steps,) + act, jnp.float32)],
                "tokens": [jax.ShapeDtypeStruct((n_dim, h, w, 3), jnp.uint8)],
                "goals": [tokens, frame, goals, mask],
                "undirected": [tokens]}

    def check_inputs(self, num_goals: int = 3, seed: int = 0) -> dict[str, tuple[np.ndarray, ...]]:
        c, rng = self.config, np.random.default_rng(seed)
        h, w = c.image_size
        act = (self.num_samples, c.len_traj_pred, c.action_dim)
        mask = np.zeros(num_goals, bool)
        mask[-1] = True  # one hidden goal: both branches of the goal mask are checked
        obs = rng.integers(0, 256, (1, c.num_frames, h, w, 3), np.uint8)
        goals = rng.integers(0, 256, (num_goals, h, w, 3), np.uint8)
        tokens = rng.standard_normal((1, c.num_frames, c.encoding_size)).astype(np.float32)
        return {"encoder": (obs, goals, mask),
                "sampler": (rng.standard_normal((1, c.encoding_size)).astype(np.float32),
                            rng.standard_normal(act).astype(np.float32),
                            rng.standard_normal((self.num_steps,) + act).astype(np.float32)),
                "tokens": (obs[0],), "goals": (tokens, obs[:, -1], goals, mask), "undirected": (tokens,)}


def run_graphs(g, inputs: dict, names=tuple(GRAPH_IO)) -> dict[str, tuple[np.ndarray, ...]]:
    """Every graph in `names` of `g` (`JaxGraphs`, `OnnxGraphs`: the same interface) on its check inputs,
    as NumPy outputs in `GRAPH_IO` order."""
    calls = {"encoder": g.encode, "sampler": g.sample, "tokens": g.frame_tokens, "goals": g.encode_tokens,
             "undirected": g.undirected_context}
    out = {}
    for name in names:
        result = calls[name](*inputs[name])
        out[name] = tuple(np.asarray(r) for r in (result if isinstance(result, tuple) else (result,)))
    return out


def reference_outputs(config: ModelConfig, variables: dict, num_inference_steps: int | None,
                      inputs: dict) -> dict[str, tuple[np.ndarray, ...]]:
    """What the JAX policy computes on the check inputs."""
    return run_graphs(JaxGraphs(config, variables, num_inference_steps), inputs)


def max_errors(got: dict, want: dict) -> dict[str, float]:
    """Max abs error of every output of the graphs a format wrote (`got`) against JAX (`want`)."""
    return {f"{graph}.{n}": float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
            for graph in got for n, a, b in zip(GRAPH_IO[graph][1], got[graph], want[graph])}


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
        files, got, extra = writer.write(stage, config, variables, specs, num_inference_steps, inputs, log)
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

