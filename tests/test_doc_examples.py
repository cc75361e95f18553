"""The Python examples of README.md and docs/runtime.md run as written (extracted from the markdown), on
a converted reference checkpoint and a small trained-shape model, so they cannot drift from the code."""

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(doc: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / doc).read_text(), re.S)


def test_the_readmes_model_example_runs_on_the_released_weights_format(reference_dir, model_cases, tmp_path,
                                                                      monkeypatch):
    """As written (its own inputs), and with the reference's inputs in place of its first paragraph: the
    model paragraph then gives the official code's samples. The reference's first two cases (one goal
    shown, one hidden), so the second pass runs the shapes the first one compiled."""
    from nomad_jax.parity import image_from_torch, obs_from_torch

    (block,) = python_blocks("README.md")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "nomad.pth").symlink_to(reference_dir / "nomad_random.pth")
    ns = {}
    exec(compile(block, "README.md", "exec"), ns)
    assert np.asarray(ns["c"]).shape == (2, 256) and np.asarray(ns["d"]).shape == (2,)
    assert np.asarray(ns["x0"]).shape == (2, 8, 2) and np.isfinite(np.asarray(ns["x0"])).all()
    with pytest.raises(TypeError, match="ImageNet-normalised floats .* got uint8"):  # raw frames refused
        ns["model"].apply(ns["variables"], np.zeros((1, 4, 96, 96, 3), np.uint8), np.zeros((1, 96, 96, 3), np.uint8),
                          np.ones((1,), bool), method=type(ns["model"]).encode)
    model_part = block.split("\n\n")[-1]
    b = 2
    assert list(model_cases["goal_hidden"][:b]) == [False, True]
    ns.update(obs=obs_from_torch(model_cases["obs_img"][:b]), goal=image_from_torch(model_cases["goal_img"][:b]),
              goal_mask=model_cases["goal_hidden"][:b], init_noise=model_cases["sampling_init_noise"][:b],
              step_noise=model_cases["sampling_step_noise"][:, :b])
    assert "obs =" not in model_part and "model = NoMaD" in model_part
    exec(compile(model_part, "README.md", "exec"), ns)
    assert np.asarray(ns["d"]).shape == (b,) and np.asarray(ns["x0"]).shape == (b, 8, 2)
    np.testing.assert_allclose(np.asarray(ns["x0"]), model_cases["sampling_out"][:b], atol=1e-4)  # the reference's


def test_the_runtime_examples_run_as_written(tiny_model, tmp_path, monkeypatch):
    from nomad_jax.artifacts import save_model
    from nomad_jax.deployment import DEPLOYMENTS

    blocks = python_blocks("docs/runtime.md")
    assert len(blocks) >= 2
    cfg, v = tiny_model
    monkeypatch.chdir(tmp_path)
    save_model(tmp_path / "runs" / "sim", cfg, v, deployment=DEPLOYMENTS["sim"])
    rng = np.random.default_rng(0)
    (tmp_path / "maps" / "office").mkdir(parents=True)
    map_images = [rng.integers(0, 256, (60, 80, 3), np.uint8) for _ in range(5)]
    for i, im in enumerate(map_images):
        Image.fromarray(im).save(tmp_path / "maps" / "office" / f"{i}.png")
    ns = {"frame_uint8": rng.integers(0, 256, (120, 160, 3), np.uint8), "stamp_s": 0.25,
          "goal_frames": map_images[:3], "map_images": map_images}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/runtime.md block {i}", "exec"), ns)
    cmd = ns["cmd"]
    assert cmd.mode == "navigate" and abs(cmd.v) <= 0.4 and abs(cmd.w) <= 1.2 and cmd.waypoint.shape == (2,)
    assert ns["loop"].deployment == DEPLOYMENTS["sim"] and isinstance(ns["reached"], bool)
    assert np.isfinite([ns["v"], ns["w"]]).all() and np.isfinite(ns["out"].distances).all()
    assert ns["policy"].metres_per_unit == pytest.approx(0.05)
