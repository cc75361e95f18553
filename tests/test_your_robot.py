"""Your own robot, end to end, exactly as docs/data.md says: bags -> RLDS -> the released weights (here
`nomad_random.pth`) -> a fine-tune with the documented command -> eval from another directory -> a map
from a bag -> a StableHLO export -> the runtime's command. Successful runs print no warning lines."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rosbags")

# A line a successful command should not print: Python's and absl's warnings, TF's and XLA's W-level logs.
WARNING = re.compile(r"^(WARNING|W\d{4} |.*Warning:|.*warnings\.warn)")


def run(cwd, *args, timeout=900):
    r = subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-4000:]
    return r


def warnings_in(r) -> list[str]:
    return [line for line in r.stderr.splitlines() if WARNING.match(line)]


def convert_drives(root, drives: int) -> tuple[list[str], dict]:
    """`drives` recorded bags converted as docs/data.md says: (the bags, the converter's report)."""
    from bags import drive_bag

    for i in range(drives):
        drive_bag(root / "bags" / f"drive{i}", seconds=40, camera_hz=10, odom_hz=50, t0=60.0 * i)
    bags = [f"bags/drive{i}" for i in range(drives)]
    conv = run(root, "nomad_jax.data.convert", "rosbag", *bags, "data/myrobot", "--dataset-name", "myrobot",
               "--image-topic", "/camera", "--odom-topic", "/odom")
    report = json.loads(conv.stdout)
    assert report["episodes"]["train"] >= 1 and report["episodes"]["test"] >= 1
    assert ("split" in report["warnings"]) == (drives == 1)
    return bags, report


def test_one_drive_is_split_by_time_and_says_so(tmp_path):
    """A single bag still gives a train and a test split (by time along the drive), with a warning."""
    _, report = convert_drives(tmp_path, 1)
    assert "time" in report["warnings"]["split"]


@pytest.mark.slow
def test_your_robot_from_bags_to_a_command(reference_dir, tmp_path):
    bags, _ = convert_drives(tmp_path, 2)
    run(tmp_path, "nomad_jax.convert", "torch", str(reference_dir / "nomad_random.pth"), "models/nomad")
    # the fine-tune exactly as docs/data.md gives it, with a small batch and few steps for the test, and
    # evaluated afterwards by the eval command only (`test_eval.every=0`; in-training evaluation is tested
    # on the tiny model)
    ft = run(tmp_path, "nomad_jax.train", "--config", "finetune", "--init-from", "models/nomad", "--data",
             "data/myrobot", "--workdir", "runs/myrobot", "--steps", "3", "batch_size=4", "test_eval.every=0")
    assert warnings_in(ft) == []
    assert "units: " in ft.stderr and "m per unit" in ft.stderr  # 0.05 m per unit there, the drives' here
    cfg = json.loads((tmp_path / "runs" / "myrobot" / "config.json").read_text())
    assert cfg["data"]["datasets"] == [str(tmp_path / "data" / "myrobot")]  # recorded as an absolute path
    from nomad_jax.training.config import TrainConfig
    from nomad_jax.training.state import lr_schedule

    sched = lr_schedule(TrainConfig.from_dict(cfg))
    assert all(sched(k) > 0 for k in range(3))
    logged = [json.loads(line) for line in (tmp_path / "runs" / "myrobot" / "metrics.jsonl").read_text().splitlines()]
    assert logged and all(r["lr"] > 0 for r in logged if "lr" in r)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    # (the full model's pictures are drawn by tests/test_eval.py's converted-reference evaluation)
    ev = run(elsewhere, "nomad_jax.eval", "--checkpoint", str(tmp_path / "runs" / "myrobot"), "--out",
             str(tmp_path / "eval"), "--num-batches", "1", "--batch-size", "4", "--pictures", "0")
    assert warnings_in(ev) == []
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert set(report["offline"]) == {"ema", "raw"} and np.isfinite(report["offline"]["ema"]["gc_dist_loss"])
    run(tmp_path, "nomad_jax.data.topomap", "--bag", bags[0], "--image-topic", "/camera", "--every-s", "4.0",
        "--out", "maps/route")
    ex = run(tmp_path, "nomad_jax.export", "runs/myrobot", "--format", "stablehlo", "--out", "exports/myrobot",
             "--num-inference-steps", "2")
    assert warnings_in(ex) == []

    from nomad_jax.runtime import Policy, RobotLoop
    from nomad_jax.runtime.topomap import load_map

    policy = Policy.from_checkpoint(tmp_path / "exports" / "myrobot")
    assert policy.metres_per_unit == pytest.approx(report_spacing(tmp_path), rel=1e-6)
    loop = RobotLoop(policy)
    route = load_map(tmp_path / "maps" / "route")
    loop.start(route, episode=0)
    for k, frame in enumerate(route[:3]):
        loop.observe(frame, 0.3 * k)
        cmd = loop.tick()
    assert cmd.mode == "navigate" and np.isfinite([cmd.v, cmd.w]).all() and cmd.waypoint.shape == (2,)
    # the ROS 2 node's loop, from the command line docs/data.md gives (without rclpy)
    from nomad_jax.runtime.ros2_node import build_loop, parse_args

    node = build_loop(parse_args(["--checkpoint", str(tmp_path / "exports" / "myrobot"), "--mode", "navigate",
                                  "--topomap", str(tmp_path / "maps" / "route"), "--max-v", "0.5", "--max-w", "1.0"]))
    assert (node.profile.max_v, node.profile.max_w) == (0.5, 1.0)
    for k, frame in enumerate(route[:3]):
        node.observe(frame, 0.3 * k)
        cmd = node.tick()
    assert 0 <= cmd.v <= 0.5 and abs(cmd.w) <= 1.0


def report_spacing(root) -> float:
    return json.loads((root / "data" / "myrobot" / "nomad_conversion.json").read_text())["metric_waypoint_spacing"]
