"""Export: ONNX graphs on ONNX Runtime and StableHLO modules agree with JAX; the policy runs an export."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import EXPORT_TOL as TOL
from conftest import tiny_deployment

from nomad_jax import digests
from nomad_jax.artifacts import save_model
from nomad_jax.export import export_model
from nomad_jax.runtime.graphs import JaxGraphs
from nomad_jax.runtime.onnx_graphs import OnnxGraphs
from nomad_jax.runtime.policy import Policy

DEPLOYMENT = tiny_deployment()


def test_onnx_graphs_match_jax_on_fresh_inputs(tiny_model, tiny_onnx):
    """Not only the export-time check inputs: another M than the one exported with, and a hidden goal; the
    sampler draws the K it was exported with (fixed, so its reshapes fold) and refuses another."""
    cfg, v = tiny_model
    meta = json.loads((tiny_onnx / "export.json").read_text())
    assert meta["opset"] >= 18 and meta["check"]["passed"] and meta["normalization"]["context_spacing_s"] == 0.25
    assert meta["deployment"] == DEPLOYMENT.to_dict() and Policy.from_checkpoint(tiny_onnx).deployment == DEPLOYMENT
    onnx, jx = OnnxGraphs(tiny_onnx), JaxGraphs(cfg, v, num_inference_steps=3)
    rng, (h, w) = np.random.default_rng(5), cfg.image_size
    obs = rng.integers(0, 256, (1, cfg.num_frames, h, w, 3), np.uint8)
    goals = rng.integers(0, 256, (5, h, w, 3), np.uint8)
    mask = np.array([False, True, False, False, True])
    for a, b in zip(onnx.encode(obs, goals, mask), jx.encode(obs, goals, mask)):
        np.testing.assert_allclose(a, np.asarray(b), atol=TOL)
    init = rng.standard_normal((3, cfg.len_traj_pred, 2)).astype(np.float32)
    z = rng.standard_normal((3, 3, cfg.len_traj_pred, 2)).astype(np.float32)
    c = np.asarray(jx.encode(obs, goals[:1], mask[:1])[0])
    np.testing.assert_allclose(onnx.sample(c, init, z), jx.sample(c, init, z), atol=TOL)
    np.testing.assert_allclose(onnx.explore(obs, init, z), jx.explore(obs, init, z), atol=TOL)
    assert onnx.num_samples == meta["num_samples"] == 3 and jx.num_samples is None
    with pytest.raises(ValueError, match="draws 3 samples, not 2 .re-export with --num-samples 2"):
        onnx.sample(c, init[:2], z[:, :2])
    # The token graphs: each frame's token, then the encoder and the undirected context from tokens.
    assert onnx.caches_frames and set(meta["graphs"]["onnx"]) == {"encoder", "films", "step", "tokens", "goals",
                                                                    "undirected"}
    tokens = onnx.frame_tokens(obs[0])
    np.testing.assert_allclose(tokens, jx.frame_tokens(obs[0]), atol=TOL)
    for a, b in zip(onnx.encode_tokens(tokens[None], obs[:, -1], goals, mask), jx.encode(obs, goals, mask)):
        np.testing.assert_allclose(a, np.asarray(b), atol=TOL)
    np.testing.assert_allclose(onnx.explore_tokens(tokens[None], init, z), jx.explore(obs, init, z), atol=TOL)


def test_policy_runs_an_onnx_export_like_the_checkpoint(tiny_dir, tiny_onnx):
    frames = [np.random.default_rng(i).integers(0, 256, (40, 50, 3), np.uint8) for i in range(6)]
    outs = []
    for path in (tiny_onnx, tiny_dir):
        kw = {} if path == tiny_onnx else {"num_inference_steps": 3}
        p = Policy.from_checkpoint(path, num_samples=3, seed=1, **kw)
        for f in frames[:4]:
            p.observe(f)
        outs.append((p.explore(), p.navigate(frames[3:])))
    (e1, n1), (e2, n2) = outs
    np.testing.assert_allclose(e1.trajectories, e2.trajectories, atol=1e-4)  # metres
    np.testing.assert_allclose(n1.distances, n2.distances, atol=1e-4)
    assert n1.subgoal == n2.subgoal
    np.testing.assert_allclose(n1.trajectories, n2.trajectories, atol=1e-4)
    with pytest.raises(ValueError, match="re-export"):
        Policy.from_checkpoint(tiny_onnx, num_inference_steps=5)
    assert Policy.from_checkpoint(tiny_onnx).k == 3  # the export's K unless asked otherwise
    with pytest.raises(ValueError, match="num_samples=4, but this export's sampler draws 3 samples"):
        Policy.from_checkpoint(tiny_onnx, num_samples=4)


def test_an_export_without_token_graphs_runs_the_whole_encoder_each_tick(tiny_model, tiny_onnx, tmp_path):
    """Exports written before the token graphs and the step graphs (the chain unrolled in one
    `sampler.onnx`) still load; their ticks equal the token and step path's."""
    import dataclasses
    import shutil

    import jax
    import jax2onnx

    from nomad_jax.runtime.graphs import sampler_fn

    old = tmp_path / "old"
    shutil.copytree(tiny_onnx, old)
    meta = json.loads((old / "export.json").read_text())
    cfg, v = tiny_model
    unrolled = sampler_fn(dataclasses.replace(cfg, conv_impl="matmul", depthwise_impl="conv"), 3, unroll=True)
    act = jax.ShapeDtypeStruct((3, cfg.len_traj_pred, 2), np.float32)
    jax2onnx.to_onnx(lambda c, i, z: unrolled(v, c, i, z), [jax.ShapeDtypeStruct((1, cfg.encoding_size), np.float32),
                     act, jax.ShapeDtypeStruct((3,) + act.shape, np.float32)], opset=18,
                     input_names=["context", "init_noise", "step_noise"], output_names=["actions"],
                     return_mode="file", output_path=str(old / "sampler.onnx"))
    meta["graphs"]["onnx"] = {"encoder": "encoder.onnx", "sampler": "sampler.onnx"}
    meta["format"] = "nomad_jax.export/1"  # as written then: no digests
    (old / "export.json").write_text(json.dumps(meta))
    (old / "digests.json").unlink()
    frames = [np.random.default_rng(i).integers(0, 256, (40, 50, 3), np.uint8) for i in range(6)]
    outs = []
    for path in (tiny_onnx, old):
        p = Policy.from_checkpoint(path, num_samples=3, seed=2)
        outs.append((p.graphs.caches_frames, [(p.explore(f).trajectories, p.navigate(frames[:2], f).distances)
                                              for f in frames]))
    assert outs[0][0] and not outs[1][0] and not Policy.from_checkpoint(old).graphs.steps_on_host
    for (e1, d1), (e2, d2) in zip(outs[0][1], outs[1][1]):
        np.testing.assert_allclose(e1, e2, atol=1e-4)
        np.testing.assert_allclose(d1, d2, atol=1e-4)


def test_onnx_policy_runs_without_jax(tiny_onnx):
    """The Jetson path: loading and running an ONNX export imports neither JAX nor TensorFlow nor torch."""
    code = ("import sys, numpy as np; from nomad_jax.runtime import Policy; "
            f"p = Policy.from_checkpoint({str(tiny_onnx)!r}); "
            "f = np.zeros((48, 64, 3), np.uint8); p.observe(f); p.explore(); p.navigate([f, f]); "
            "bad = [m for m in ('jax', 'flax', 'tensorflow', 'torch') if m in sys.modules]; assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.slow
def test_converted_reference_checkpoint_exports(reference_model, tmp_path):
    """The released-weights path: nomad.pth -> our converter -> ONNX, checked against JAX (full-size model)."""
    cfg, v = reference_model
    src = save_model(tmp_path / "nomad", cfg, v, source="nomad_random.pth")
    meta = export_model(src, tmp_path / "onnx", "onnx", num_inference_steps=1, log=lambda m: None)
    errs = meta["check"]["max_abs_error"]
    assert set(errs) == {"encoder.context", "encoder.distance", "sampler.actions", "tokens.tokens",
                         "goals.context", "goals.distance", "undirected.context"}
    assert max(errs.values()) <= TOL, errs


@pytest.mark.slow
def test_stablehlo_round_trip_and_failed_check_leaves_no_export(tiny_dir, tmp_path):
    meta = export_model(tiny_dir, tmp_path / "shlo", "stablehlo", num_inference_steps=2, log=lambda m: None)
    assert max(meta["check"]["max_abs_error"].values()) <= TOL
    assert sorted(p.name for p in (tmp_path / "shlo").iterdir()) == ["digests.json", "encoder.stablehlo",
                                                                      "export.json", "sampler.stablehlo"]
    frames = [np.random.default_rng(i).integers(0, 256, (40, 50, 3), np.uint8) for i in range(4)]
    outs = []
    for p in (Policy.from_checkpoint(tmp_path / "shlo", num_samples=3),
              Policy.from_checkpoint(tiny_dir, num_samples=3, num_inference_steps=2)):
        for f in frames:
            p.observe(f)
        outs.append((p.explore().trajectories, p.navigate(frames[:2]).distances))
    for a, b in zip(*outs):
        np.testing.assert_allclose(a, b, atol=1e-4)
    with pytest.raises(FileExistsError, match="not empty"):
        export_model(tiny_dir, tmp_path / "shlo", "stablehlo", log=lambda m: None)
    with pytest.raises(RuntimeError, match="disagree"):  # an impossible tolerance makes the check fail
        export_model(tiny_dir, tmp_path / "bad", "stablehlo", num_inference_steps=2, tolerance=-1.0,
                     log=lambda m: None)
    kept = list(tmp_path.glob(".bad.*"))  # the writer's own staging directory, named in the error
    assert not (tmp_path / "bad").exists() and len(kept) == 1 and (kept[0] / "export.json").is_file()


def test_an_export_that_failed_its_check_is_refused_unless_asked(tiny_onnx, tmp_path):
    """What a failed export leaves in its staging directory (check "passed": false) does not load by accident."""
    import shutil

    partial = tmp_path / "export.partial"
    shutil.copytree(tiny_onnx, partial)
    meta = json.loads((partial / "export.json").read_text())
    meta["check"]["passed"] = False
    (partial / "export.json").write_text(json.dumps(meta))
    digests.record(partial)  # as the failed export's writer leaves it
    with pytest.raises(ValueError, match="failed its check against JAX"):
        Policy.from_checkpoint(partial)
    assert Policy.from_checkpoint(partial, allow_failed_check=True).config == meta_config(meta)


def test_export_refuses_to_write_over_its_own_checkpoint(tiny_dir, capsys):
    from nomad_jax.export.__main__ import main

    assert main([str(tiny_dir), "--out", str(tiny_dir), "--overwrite"]) == 1
    assert "overlaps the input" in capsys.readouterr().err and (tiny_dir / "model.json").is_file()
    with pytest.raises(SystemExit):  # argparse: --num-samples must be >= 1 (0 used to mean "all")
        main([str(tiny_dir), "--out", str(tiny_dir.parent / "x"), "--num-samples", "0"])
    assert "must be an integer >= 1" in capsys.readouterr().err


def meta_config(meta):
    from nomad_jax.config import ModelConfig

    return ModelConfig.from_dict(meta["model"])
