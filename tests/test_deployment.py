"""One deployment: the settings a checkpoint records are the ones the ROS 2 node and the simulator drive
it with, through one loop (`runtime.RobotLoop`)."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from nomad_jax import digests
from nomad_jax.artifacts import read_deployment, save_model
from nomad_jax.deployment import DEPLOYMENTS, DeploymentConfig, resolve
from nomad_jax.runtime.ros2_node import build_loop, parse_args
from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
from nomad_jax.sim.policies import Task
from nomad_jax.sim.world import Pose
from nomad_jax.training.config import get_train_config

RECORDED = resolve(DEPLOYMENTS["sim"], radius=2, detect_threshold=6.0)


@pytest.fixture(scope="module")
def checkpoint(tiny_model, tmp_path_factory):
    cfg, v = tiny_model
    return save_model(tmp_path_factory.mktemp("dep") / "model", cfg, v, deployment=RECORDED)


def frames(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (24, 32, 3), np.uint8) for _ in range(n)]


@pytest.mark.parametrize("mode", ["navigate", "explore"])
def test_the_ros2_nodes_loop_and_the_simulator_adapter_give_the_same_commands(checkpoint, tmp_path, mode):
    """Fed the same frames (and map, or goal image), the node's loop (built from its command line, without
    rclpy) and the simulator's adapter send the same (v, omega) tick for tick, under the recorded settings."""
    images, goal = frames(6, 1), frames(1, 2)[0]
    (tmp_path / "map").mkdir()
    for i, im in enumerate(images):
        Image.fromarray(im).save(tmp_path / "map" / f"{i}.png")
    Image.fromarray(goal).save(tmp_path / "goal.png")
    where = ["--topomap", str(tmp_path / "map")] if mode == "navigate" else ["--goal", str(tmp_path / "goal.png")]
    node = build_loop(parse_args(["--checkpoint", str(checkpoint), "--mode", mode] + where))
    sim = NoMaDSimPolicy.from_checkpoint(checkpoint)
    sim.reset(Task("navigation", images[-1], images, 0.25) if mode == "navigate"
              else Task("exploration", goal, [], 0.25))
    assert node.deployment == sim.deployment == RECORDED
    sent = {"node": [], "sim": []}
    for k, frame in enumerate(frames(12, 3), start=1):
        node.observe(frame, k * 0.25)
        sent["node"].append(node.tick())
        sent["sim"].append(sim.act(frame, Pose(0.0, 0.0, 0.0)))
    assert [(c.v, c.w) for c in sent["node"]] == sent["sim"]
    assert any(v != 0 or w != 0 for v, w in sent["sim"])  # the commands say something
    assert all(abs(v) <= RECORDED.profile.max_v and abs(w) <= RECORDED.profile.max_w for v, w in sent["sim"])


def test_deployment_flags_override_single_recorded_fields(checkpoint, capsys):
    args = ["--checkpoint", str(checkpoint), "--subgoal-ahead", "1", "--close-threshold", "3", "--profile", "locobot"]
    d = build_loop(parse_args(args)).deployment
    assert (d.subgoal_ahead, d.close_threshold, d.profile) == (1, 3.0, DEPLOYMENTS["reference"].profile)
    assert d.radius == RECORDED.radius and d.detect_threshold == 6.0  # the rest as recorded
    d = build_loop(parse_args(["--checkpoint", str(checkpoint), "--deployment", "reference"])).deployment
    assert d == DEPLOYMENTS["reference"]
    assert build_loop(parse_args(["--checkpoint", str(checkpoint), "--close-threshold", "off"])).deployment == RECORDED
    # a robot of one's own: its limits and rate over the recorded profile, or over a named one
    loop = build_loop(parse_args(["--checkpoint", str(checkpoint), "--max-v", "0.8", "--rate", "3.3"]))
    assert loop.deployment.profile == dataclasses.replace(RECORDED.profile, max_v=0.8, rate=3.3)
    assert loop.profile.dt == pytest.approx(1 / 3.3)  # the node's timer period
    d = build_loop(parse_args(["--checkpoint", str(checkpoint), "--profile", "locobot", "--max-w", "1.0"])).deployment
    assert d.profile == dataclasses.replace(DEPLOYMENTS["reference"].profile, max_w=1.0)
    with pytest.raises(SystemExit):
        parse_args(["--checkpoint", str(checkpoint), "--max-v", "-1"])
    from nomad_jax.sim.benchmark import main as benchmark

    assert benchmark(["navigation-tiny", "--policy", str(checkpoint), "--out", "unused", "--rate", "5"]) == 2
    assert "--rate 5.0: the simulator steps at 4.0 Hz" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--recovery on needs --odom-topic"):
        build_loop(parse_args(["--checkpoint", str(checkpoint), "--recovery", "on"]))
    with pytest.raises(SystemExit):
        parse_args(["--checkpoint", str(checkpoint), "--mode", "navigate"])  # no --topomap


def test_the_node_checks_a_models_files_once(checkpoint, monkeypatch):
    """The recorded deployment comes from the same read as the weights: a robot's start verifies the
    model's digests once, and the flags still replace single fields of what it records."""
    import nomad_jax.artifacts as artifacts

    checked = []
    monkeypatch.setattr(artifacts, "verify", lambda d: checked.append(d) or digests.verify(d))
    loop = build_loop(parse_args(["--checkpoint", str(checkpoint), "--radius", "3"]))
    assert len(checked) == 1 and loop.deployment == resolve(RECORDED, radius=3)


def test_a_recipe_records_its_deployment_and_overrides_reach_single_fields():
    assert get_train_config("sim").deployment == DEPLOYMENTS["sim"]
    assert get_train_config("nomad").deployment == DEPLOYMENTS["reference"]
    cfg = get_train_config("nomad", **{"deployment.close_threshold": None, "deployment.profile.max_v": 0.5})
    assert cfg.deployment.close_threshold is None and cfg.deployment.profile.max_v == 0.5
    assert DeploymentConfig.from_dict(cfg.deployment.to_dict()) == cfg.deployment
    with pytest.raises(ValueError, match="subgoal_ahead must be in 1 ... radius"):
        get_train_config("nomad", **{"deployment.subgoal_ahead": 9})
    with pytest.raises(ValueError, match="deployment: unknown fields"):
        DeploymentConfig.from_dict({"radius": 4, "speed": 1})


def test_a_model_without_a_recorded_deployment_is_driven_with_the_references(tiny_model, tmp_path, caplog):
    import json

    cfg, v = tiny_model
    d = save_model(tmp_path / "m", cfg, v)
    assert read_deployment(d) == DEPLOYMENTS["reference"]
    meta = json.loads((d / "model.json").read_text())
    meta["deployment"]["radius"] = 0
    (d / "model.json").write_text(json.dumps(meta))
    digests.record(d)  # a writer's mistake, not a damaged file
    with pytest.raises(ValueError, match="model.json: deployment: deployment.radius must be an integer >= 1"):
        read_deployment(d)
    del meta["deployment"]  # as a model directory written before deployments were recorded
    meta["format"] = "nomad_jax.model/1"
    (d / "model.json").write_text(json.dumps(meta))
    (d / "digests.json").unlink()
    assert read_deployment(d) == DEPLOYMENTS["reference"]
    assert "records no deployment (model.json): it is driven with the reference's" in caplog.text


def test_the_ros2_node_without_rclpy_says_so_in_one_line(checkpoint):
    code = ("import sys\ntry:\n    import rclpy\n    sys.exit(3)\nexcept ImportError:\n    pass\n"
            "from nomad_jax.runtime.ros2_node import main\nmain(sys.argv[1:])\n")
    r = subprocess.run([sys.executable, "-c", code, "--checkpoint", str(checkpoint)], capture_output=True, text=True)
    if r.returncode == 3:
        pytest.skip("rclpy is installed here")
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].startswith("error: the ROS 2 node needs rclpy")


def test_a_non_finite_policy_output_never_becomes_a_command(checkpoint, caplog):
    """A damaged model's NaN reaches neither the base nor the log every tick: the loop stops and warns once
    an episode, on any backend (the check is on the policy's outputs)."""
    node = build_loop(parse_args(["--checkpoint", str(checkpoint)]))  # undirected exploration
    graphs = node.policy.graphs

    class Broken:
        def __getattr__(self, name):
            return getattr(graphs, name)

        def explore_tokens(self, *a):
            return np.full_like(np.asarray(graphs.explore_tokens(*a)), np.nan)

        def explore(self, *a):
            return np.full_like(np.asarray(graphs.explore(*a)), np.nan)

    node.policy.graphs = Broken()
    cmds = []
    for k, frame in enumerate(frames(4, 5), start=1):
        node.observe(frame, k * 0.25)
        cmds.append(node.tick())
    assert [(c.v, c.w, c.mode) for c in cmds] == [(0.0, 0.0, "fault")] * 4
    assert caplog.text.count("not finite") == 1 and node.stats()["fault_ticks"] == 4
    node.start(episode=1)
    node.observe(frames(1, 6)[0], 10.0)
    assert node.tick().mode == "fault" and caplog.text.count("not finite") == 2  # once more: a new episode
