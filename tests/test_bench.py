"""The benchmarks' contract: standard output is exactly one JSON object, holding what was measured."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _bench(*args, cwd=None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)} if cwd else None
    r = subprocess.run([sys.executable, "-m", "nomad_jax.bench", *args], capture_output=True, text=True, timeout=900,
                       cwd=cwd, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)  # the whole of stdout: one object, nothing before or after it


@pytest.mark.slow
def test_bench_train_reports_growth_with_batch_size():
    out = _bench("train", "--preset", "tiny", "--batch-size", "4", "8", "--steps", "2")
    assert [r["batch_size"] for r in out["by_batch_size"]] == [4, 8] and out["compute_dtype"] == "float32"
    for r in out["by_batch_size"]:
        assert r["samples_per_s"] > 0 and r["xla_gflop_per_step"] > 0 and r["xla_temp_mb"] > 0
    assert out["by_batch_size"][1]["xla_gflop_per_step"] > out["by_batch_size"][0]["xla_gflop_per_step"]
    assert not any("reference" in k for k in out)  # only what it measured


@pytest.mark.slow
def test_bench_inference_reports_how_the_ticks_grow():
    out = _bench("inference", "--preset", "tiny", "--onnx", "none", "--runs", "2", "--scaling")
    (grow,) = [v for k, v in out.items() if k.startswith("jax_") and k.endswith("_cpu_scaling")]
    assert out["checkpoint"] == {"preset": "tiny", "weights": "random"}
    assert list(grow["navigate_tick_ms_by_goals"]) == ["1", "2", "4", "8", "16", "32"]
    assert list(grow["explore_tick_ms_by_samples"]) == ["1", "2", "4", "8", "16", "32"]
    assert list(grow["explore_tick_ms_by_steps"]) == ["1", "2", "5", "10"]
    assert all(v > 0 for table in grow.values() for v in table.values())


@pytest.mark.slow
def test_bench_inference_exports_once_with_its_progress_off_stdout(tmp_path):
    """`--onnx auto` exports the model into ./runs/bench/ on first use; the exporter's progress lines go
    to stderr, so stdout stays one JSON object, and the second run reuses the export. One denoising step
    (`--steps 1`, its own export directory): the export's unrolled sampler grows with the steps."""
    args = ("inference", "--preset", "tiny", "--onnx", "auto", "--runs", "2", "--steps", "1")
    first = _bench(*args, cwd=tmp_path)
    export = tmp_path / "runs" / "bench" / "onnx-tiny-1steps" / "export.json"
    assert export.is_file() and any(k.startswith("onnxruntime_") for k in first) and first["denoising_steps"] == 1
    written = export.stat().st_mtime_ns
    _bench(*args, cwd=tmp_path)
    assert export.stat().st_mtime_ns == written
    # An export from before the token graphs or the fixed K counts as outdated (`--onnx auto` exports
    # again): its ticks would encode the whole context, or compute the sampler's shapes at run time.
    from nomad_jax.bench.inference import current_export

    assert current_export(export.parent)
    meta = json.loads(export.read_text())
    dynamic = json.loads(json.dumps(meta))
    dynamic["inputs"]["step"]["x"][0] = "K"  # as an export with K symbolic records it
    export.write_text(json.dumps(dynamic))
    assert not current_export(export.parent)
    meta["graphs"]["onnx"] = {k: meta["graphs"]["onnx"][k] for k in ("encoder", "films", "step")}
    export.write_text(json.dumps(meta))
    assert not current_export(export.parent)
