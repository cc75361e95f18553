"""Simulator: determinism, seed ranges, the expert, benchmarks that tell good from bad, collected data."""

import json
import math

import numpy as np
import pytest
from conftest import label_spec

from nomad_jax.sim import TEST_SEEDS, TRAIN_SEEDS


def test_seed_ranges_disjoint():
    from nomad_jax.sim import BENCHMARK_WORLDS, DATASET_TEST_WORLDS, dataset_test_world, episode_id

    assert not set(TRAIN_SEEDS) & set(TEST_SEEDS)
    tests = {dataset_test_world(i) for i in range(DATASET_TEST_WORLDS)}
    assert len(tests) == DATASET_TEST_WORLDS and not tests & set(TEST_SEEDS[:BENCHMARK_WORLDS])
    assert dataset_test_world(DATASET_TEST_WORLDS) == dataset_test_world(0)  # wraps round within its range
    assert episode_id("test", 0) > episode_id("train", 10**5)


def test_world_blocks_are_disjoint_held_out_sets():
    """`--worlds B`: every (benchmark, block) uses its own unseen worlds, none shared with another block,
    the other benchmark or the dataset's test worlds."""
    from nomad_jax.sim import BENCHMARK_WORLDS, TEST_SEEDS, TRAIN_SEEDS
    from nomad_jax.sim.benchmark import WORLD_BLOCK, WORLD_BLOCKS, benchmark_spec

    seen = {}
    for name in ("navigation", "exploration"):
        for b in range(WORLD_BLOCKS):
            off = benchmark_spec(name, b).seed_offset
            block = {TEST_SEEDS[off + k] for k in range(WORLD_BLOCK)}
            assert off + WORLD_BLOCK <= BENCHMARK_WORLDS and not block & set(TRAIN_SEEDS)
            for other, seeds in seen.items():
                assert not block & seeds, (name, b, other)
            seen[(name, b)] = block
    assert benchmark_spec("navigation", 0) == benchmark_spec("navigation")
    with pytest.raises(ValueError, match="--worlds must be a block"):
        benchmark_spec("navigation", WORLD_BLOCKS)


def test_same_seed_same_frames_and_poses():
    from nomad_jax.sim.expert import expert_episode

    a = expert_episode(5, 1, 12, image_size=(48, 64), rows=1, cols=2)
    b = expert_episode(5, 1, 12, image_size=(48, 64), rows=1, cols=2)
    np.testing.assert_array_equal(a["position"], b["position"])
    np.testing.assert_array_equal(a["yaw"], b["yaw"])
    for x, y in zip(a["frames"], b["frames"]):
        np.testing.assert_array_equal(x, y)
    c = expert_episode(6, 1, 12, image_size=(48, 64), rows=1, cols=2)
    assert not np.array_equal(a["frames"][0], c["frames"][0])


def test_the_expert_arcs_round_instead_of_turning_in_place_with_a_turn_speed():
    """`turn_speed` (collect --turn-speed, the `minisim_arcs` dataset): the expert keeps moving forward in
    sharp turns, so no tick of its tour stands still; without it some ticks turn in place. A speed the
    expert never cruises at is refused by the flag's name."""
    from nomad_jax.sim.collect import collect
    from nomad_jax.sim.expert import expert_episode

    def steps(turn_speed):
        ep = expert_episode(TRAIN_SEEDS[0], 4, 60, (24, 32), turn_speed=turn_speed)
        return np.linalg.norm(np.diff(ep["position"], axis=0), axis=1), ep["collisions"]

    still, _ = steps(0.0)
    moving, collisions = steps(0.1)
    assert np.sum(still < 0.005) >= 3, np.sort(still)[:5]  # a turn in place: under 2 cm/s
    assert collisions == 0 and moving.min() >= 0.1 * 0.25 * 0.95, np.sort(moving)[:5]  # 0.1 m/s at 4 Hz
    with pytest.raises(ValueError, match="--turn-speed 0.5"):
        collect("unused", episodes=1, turn_speed=0.5)


def test_unicycle_odometry_and_collisions():
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.world import Pose, World

    layout = make_layout(3, 1, 2)
    w = World(layout, (32, 32))
    c = layout.rooms[0].center
    w.set_pose(Pose(c[0], c[1], 0.0))
    w.step(0.4, 0.0)  # 0.25 s at 0.4 m/s straight ahead (+x)
    assert np.allclose(w.pose.xy, [c[0] + 0.1, c[1]]) and w.collisions == 0
    w.set_pose(Pose(c[0], c[1], np.pi / 2))
    for _ in range(40):  # drive north into the wall: one contact, counted once
        w.step(0.4, 0.0)
    assert w.collisions == 1 and w.pose.y < layout.rooms[0].y1
    pressed = w.pose
    w.step(0.4, 1.2)  # pressed against the wall and turning: the move is refused, the whole turn is not
    assert np.allclose(w.pose.xy, pressed.xy, atol=0.02) and np.isclose(w.pose.yaw - pressed.yaw, 1.2 * w.dt)
    w.close()


@pytest.mark.parametrize("name", ["navigation-tiny", "exploration-tiny"])
def test_benchmark_tells_expert_from_random(name, tmp_path):
    from nomad_jax.sim.benchmark import BENCHMARKS, run_benchmark
    from nomad_jax.sim.policies import builtin_policy

    good_rep = run_benchmark(name, builtin_policy("expert"), tmp_path / "e", progress=False)
    good = good_rep["summary"]
    bad = run_benchmark(name, builtin_policy("random"), tmp_path / "r", progress=False)["summary"]
    assert good["success_rate"] == 1.0 and good["collisions_per_episode"] == 0
    radius = BENCHMARKS[name].success_radius  # how near each drive came: within it for every success
    assert all(e["nearest_to_goal_m"] < radius for e in good_rep["episodes"])
    assert bad["success_rate"] <= 0.5
    episodes = json.loads((tmp_path / "e" / "report.json").read_text())["episodes"]
    away = [e["start_heading_off_deg"] > 90 for e in episodes]
    assert all(0 <= e["start_heading_off_deg"] <= 180 for e in episodes)
    assert good["facing_away_episodes"] == sum(away)
    assert good["success_rate_facing_route"] == (1.0 if not all(away) else None)
    # the expert turns toward its route on the spot before it drives off
    assert all(0 <= e["drive_off_heading_off_deg"] <= 90 for e in episodes)
    assert (tmp_path / "e" / "report.json").is_file() and (tmp_path / "e" / "episode_000.png").is_file()


def test_a_goal_reached_on_the_budgets_last_step_counts():
    import dataclasses

    from nomad_jax.sim.benchmark import benchmark_spec, run_episode
    from nomad_jax.sim.policies import builtin_policy

    spec = benchmark_spec("exploration-tiny")
    needed = run_episode(spec, 0, builtin_policy("expert"))
    assert needed["success"] and needed["ticks"] < spec.budget_ticks
    exact = run_episode(dataclasses.replace(spec, budget_ticks=needed["ticks"]), 0, builtin_policy("expert"))
    short = run_episode(dataclasses.replace(spec, budget_ticks=needed["ticks"] - 1), 0, builtin_policy("expert"))
    assert exact["success"] and exact["ticks"] == needed["ticks"]  # its last step arrived: a success
    assert not short["success"] and short["ticks"] == needed["ticks"] - 1


def test_an_episode_replays_alone_with_its_own_draws():
    """A policy's random draws in an episode come from its seed and the episode's (`Task.seed`), not from
    what the episodes before it drew: episode 1 run alone is episode 1 of the benchmark, tick for tick."""
    from nomad_jax.sim.benchmark import benchmark_spec, run_benchmark, run_episode
    from nomad_jax.sim.policies import builtin_policy

    both = run_benchmark("exploration-tiny", builtin_policy("random"), progress=False)["episodes"]
    alone = run_episode(benchmark_spec("exploration-tiny"), 1, builtin_policy("random"))
    keys = ("ticks", "path_length_m", "collisions", "nearest_to_goal_m")
    assert [alone[k] for k in keys] == [both[1][k] for k in keys]
    other = run_episode(benchmark_spec("exploration-tiny"), 1, builtin_policy("random", seed=1))
    assert [other[k] for k in keys] != [alone[k] for k in keys]  # the policy's seed still matters


def test_start_heading_off_says_whether_a_start_faces_its_route():
    from nomad_jax.sim.benchmark import start_heading_off_deg
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.planner import Planner
    from nomad_jax.sim.world import Pose

    layout = make_layout(TEST_SEEDS[3], 1, 2)
    planner = Planner(layout)
    rng = np.random.default_rng(1)
    start, goal = planner.random_free_point(rng), planner.random_free_point(rng)
    while planner.path_length(start, goal) < 2.0:
        goal = planner.random_free_point(rng)
    path = planner.plan(start, goal)
    p = path[int(np.argmax(np.linalg.norm(path - start, axis=1) > 0.5))]
    along = math.atan2(p[1] - start[1], p[0] - start[0])
    offs = [start_heading_off_deg(planner, Pose(float(start[0]), float(start[1]), along + a), goal)
            for a in (0.0, math.pi / 2, -math.pi / 2, math.pi)]
    np.testing.assert_allclose(offs, [0.0, 90.0, 90.0, 180.0], atol=0.2)


def test_oracle_waypoints_reach_the_goal_through_the_runtime_controller():
    """The expert's future as a predicted trajectory, through the runtime's waypoint choice and controller,
    from a start facing away from the way: turning in place moves the early waypoints by nothing, which
    the controller reads as "stop"; skipping to a later waypoint turns the robot and reaches the goal."""
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.planner import Planner
    from nomad_jax.sim.policies import Task, WaypointOraclePolicy
    from nomad_jax.sim.world import Pose, World

    layout = make_layout(TEST_SEEDS[3], 1, 2)
    planner = Planner(layout)
    rng = np.random.default_rng(0)
    start, goal = planner.random_free_point(rng), planner.random_free_point(rng)
    while layout.room_at(start) == layout.room_at(goal):
        goal = planner.random_free_point(rng)
    path = planner.plan(start, goal)
    away = math.atan2(*(path[1] - path[0])[::-1]) + math.pi
    w = World(layout, (24, 32))
    driven = {}
    try:
        for min_wp in (0.0, 0.05):
            policy = WaypointOraclePolicy(min_waypoint_m=min_wp)
            policy.reset(Task("navigation", None, [], w.dt, layout, np.asarray(goal)))
            w.set_pose(Pose(float(start[0]), float(start[1]), away))
            w.reset_counters()
            for _ in range(150):
                if np.linalg.norm(w.pose.xy - goal) < 0.5:
                    break
                w.step(*policy.act(None, w.pose))
            driven[min_wp] = (w.path_length, float(np.linalg.norm(w.pose.xy - goal)), w.collisions)
    finally:
        w.close()
    assert driven[0.0][0] < 0.05, driven  # stalls at the start, turned away
    assert driven[0.05][1] < 0.5 and driven[0.05][2] == 0, driven


def test_episode_picture_shows_localisation_and_collisions(tmp_path):
    """A policy that drives straight into a wall while claiming to be at the goal node: the picture has the
    per-tick localisation links (light blue) and a red X where the contact began."""
    import cv2

    from nomad_jax.sim.benchmark import benchmark_spec, run_episode
    from nomad_jax.sim.topdown import TopDown

    class Straight:
        def reset(self, task):
            self.localised_node = len(task.map_images) - 1

        def act(self, frame, pose):
            return 0.5, 0.0

    result = run_episode(benchmark_spec("navigation-tiny"), 0, Straight(), tmp_path)
    assert result["collisions"] >= 1
    picture = cv2.imread(str(tmp_path / "episode_000.png"))[:, :, ::-1].reshape(-1, 3)
    colours = {tuple(c) for c in picture}
    assert (120, 170, 230) in colours and (220, 0, 0) in colours
    assert TopDown.links.__doc__ and TopDown.crosses.__doc__


def test_benchmark_on_a_second_block_of_worlds(tmp_path):
    from nomad_jax.sim.benchmark import main

    assert main(["navigation-tiny", "--policy", "expert", "--episodes", "1", "--worlds", "1", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["worlds"] == 1 and rep["summary"]["success_rate"] == 1.0
    assert rep["episodes"][0]["world_seed"] != 1_000_000  # block 0's first world
    assert rep["deployment"] == {}  # the navigator's settings a checkpoint ran with; none for the expert
    for flag in (["--subgoal-ahead", "2"], ["--revisit", "2"], ["--goal-hold", "4"]):  # a checkpoint's settings
        assert main(["navigation-tiny", "--policy", "expert", *flag, "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_collected_dataset_loads_with_correct_labels(tmp_path):
    import tensorflow_datasets as tfds

    from nomad_jax.camera import CAMERA
    from nomad_jax.config import get_model_config
    from nomad_jax.data.labels import LabelSpec, compute_labels
    from nomad_jax.data.pipeline import DataConfig, iterate
    from nomad_jax.data.registry import resolve
    from nomad_jax.sim.collect import collect

    rep = collect(tmp_path / "sim", episodes=2, test_episodes=1, frames=30, image_size=(48, 64), progress=False)
    meta = json.loads((tmp_path / "sim" / "nomad_conversion.json").read_text())
    assert meta["metric_waypoint_spacing"] == rep["metric_waypoint_spacing"] > 0
    assert meta["camera"] == CAMERA.record() == {"height_m": 0.5, "fov_y_deg": 100.0}
    builder = tfds.builder_from_directory(str(tmp_path / "sim"))
    poses = {}
    for ep in tfds.as_numpy(builder.as_dataset(split="train")):
        steps = list(ep["steps"])
        poses[int(ep["episode_metadata"]["episode_id"])] = (
            np.stack([s["observation"]["position"] for s in steps]),
            np.stack([s["observation"]["yaw"][0] for s in steps]))
    cfg = DataConfig(datasets=(str(tmp_path / "sim"),), shuffle_buffer=32, negative_buffer=16)
    b = next(iterate(cfg, get_model_config("tiny"), "train", 6, seed=0))
    assert b["obs"].shape == (6, 4, 32, 32, 3)
    labels = LabelSpec.of(cfg, get_model_config("tiny"), resolve(str(tmp_path / "sim")))
    assert labels.metric_waypoint_spacing == meta["metric_waypoint_spacing"]
    for i in range(6):
        pos, yaw = poses[int(b["episode_id"][i])]
        neg = bool(b["goal_is_negative"][i])
        lab = compute_labels(pos, yaw, int(b["time"][i]), int(b["time"][i] if neg else b["goal_time"][i]), neg, labels)
        np.testing.assert_allclose(b["actions"][i], lab["actions"], atol=1e-5)
        assert b["distance"][i] == lab["distance"]


class _RecordingWalk:
    """The random walk, recording the poses it is given (its own drive)."""

    def __init__(self, seed):
        from nomad_jax.sim.policies import RandomWalkPolicy

        self.walk, self.poses = RandomWalkPolicy(seed), []

    def reset(self, task):
        self.walk.reset(task)
        self.poses = []

    def act(self, frame, pose):
        self.poses.append(pose.xy)
        return self.walk.act(frame, pose)


def _drive(fork_every, fork_ticks=20):
    from nomad_jax.sim.benchmark import BENCHMARKS
    from nomad_jax.sim.dagger import drive_and_fork

    policy, branches = _RecordingWalk(3), []
    gen = drive_and_fork(BENCHMARKS["navigation-tiny"], 17, np.random.default_rng(0), policy, fork_every=fork_every,
                         fork_ticks=fork_ticks, context_frames=3, turn_speed=0.0, image_size=(48, 64), max_ticks=24)
    while True:
        try:
            branches.append(next(gen))
        except StopIteration as done:
            return np.array(policy.poses), branches, done.value


def test_expert_branches_start_from_the_policys_own_states_and_leave_its_drive_alone():
    """`sim.dagger`: a branch opens with the policy's last 3 frames and poses, then the expert drives
    toward the task's goal; the policy's drive is the one it makes with no branches at all."""
    from nomad_jax.sim.benchmark import BENCHMARKS, setup_in_world

    poses, branches, summary = _drive(fork_every=4)
    alone, no_branches, _ = _drive(fork_every=1000)
    assert no_branches == [] and len(branches) == summary["branches"] == 5  # ticks 4, 8, ..., 20
    np.testing.assert_allclose(poses, alone)  # each branch's world was put back
    _, planner, _, goal = setup_in_world(BENCHMARKS["navigation-tiny"], 17, np.random.default_rng(0))
    for b in branches:
        t = b["fork_tick"]
        assert len(b["frames"]) == len(b["position"]) == 3 + 1 + 20
        np.testing.assert_allclose(b["position"][:4], poses[t - 3:t + 1])
        left = [planner.path_length(p, goal) for p in b["position"][3:]]
        assert min(left) < max(0.3, left[0] - 0.3), (t, left[0], min(left))  # the expert heads for the goal


def test_correction_dataset_labels_are_the_experts_in_the_policys_units(tmp_path):
    """The written branches load through the pipeline; every sample starts at or after the branch point
    (so its action labels are the expert's), in the label unit given (the policy's data's spacing)."""
    from nomad_jax.config import Corrections, get_model_config
    from nomad_jax.data.pipeline import DataConfig, iterate
    from nomad_jax.sim.dagger import collect_corrections

    out = tmp_path / "dagger"
    settings = Corrections(tasks=1, test_tasks=1, kinds=("navigation-tiny",), fork_ticks=16, max_ticks=12)
    rep = collect_corrections(out, _RecordingWalk(0), settings, metric_waypoint_spacing=0.09, image_size=(48, 64),
                              progress=False)
    meta = json.loads((out / "nomad_conversion.json").read_text())
    assert meta["metric_waypoint_spacing"] == 0.09 and 0 < meta["measured_step_m"] and meta["policy_frames_per_episode"] == 3
    assert rep["num_steps"]["train"] == 2 * (3 + 1 + 16)  # branches at ticks 4 and 8
    cfg = DataConfig(datasets=(str(out),), shuffle_buffer=16, negative_buffer=8)
    b = next(iterate(cfg, get_model_config("tiny"), "train", 8, seed=0))
    assert b["obs"].shape[1] == 4 and (b["time"] >= 3).all()
    with pytest.raises(ValueError, match="--fork-ticks 8: a branch must be longer than the policy's 8 frames"):
        collect_corrections(tmp_path / "short", _RecordingWalk(0), Corrections(tasks=1, fork_ticks=8), progress=False)
    assert not (tmp_path / "short").exists()


def test_a_generated_dataset_from_another_camera_is_refused_by_name(tmp_path, monkeypatch):
    """A registry simulator dataset rendered by another camera (or before cameras were recorded) stops
    training, and any other reader that resolves it by name or by directory (eval, bench data), with a
    one-line error naming the dataset and its path; it is neither used nor regenerated over. One from this
    camera is used as it is, from $NOMAD_DATA_DIR too."""
    import nomad_jax.data.registry as registry
    from nomad_jax.camera import CAMERA
    from nomad_jax.recipe import ensure_default_data
    from nomad_jax.training.config import get_train_config

    d = tmp_path / "minisim"
    d.mkdir()
    (d / "dataset_info.json").write_text("{}")
    monkeypatch.setattr(registry, "load_registry", lambda: {"minisim": {"format": "sim", "path": str(d)}})
    cfg = get_train_config("tiny")
    meta = {"dataset_name": "minisim", "metric_waypoint_spacing": 0.1}
    for old in (None, {**CAMERA.record(), "fov_y_deg": 60.0}):
        (d / "nomad_conversion.json").write_text(json.dumps(meta if old is None else {**meta, "camera": old}))
        for read in (lambda: ensure_default_data(cfg), lambda: registry.resolve("minisim"),
                     lambda: registry.resolve(str(d))):
            with pytest.raises(ValueError, match=f"dataset 'minisim' at {d} was rendered with camera {old}"):
                read()
    (d / "nomad_conversion.json").write_text(json.dumps({**meta, "camera": CAMERA.record()}))
    ensure_default_data(cfg)
    assert registry.resolve(str(d)).metric_waypoint_spacing == 0.1
    assert sorted(p.name for p in d.iterdir()) == ["dataset_info.json", "nomad_conversion.json"]
    # in $NOMAD_DATA_DIR: used from there, and nothing is generated at the registered path
    monkeypatch.setattr(registry, "load_registry", lambda: {"minisim": {"format": "sim", "path": str(tmp_path / "no")}})
    monkeypatch.setenv("NOMAD_DATA_DIR", str(tmp_path))
    ensure_default_data(cfg)
    assert registry.resolve("minisim").path == str(d) and not (tmp_path / "no").exists()


def test_sim_action_stats_cover_the_expert_and_spread_its_deltas():
    """Deviation "sim-action-stats": the simulator presets' action statistics hold the expert's labels inside [-1, 1]
    (all but the tail of a U-turn's backward steps, which the sampler's clip caps at -0.5 units) and
    spread the normalised deltas at least 3x wider than the reference's GNM ones."""
    from nomad_jax.config import ActionStats
    from nomad_jax.data.labels import compute_labels
    from nomad_jax.sim.expert import expert_episode
    from nomad_jax.training.config import SIM_ACTION_STATS, get_train_config

    assert {get_train_config(n).model.action_stats for n in ("sim", "sim_large", "demo")} == {SIM_ACTION_STATS}
    assert get_train_config("nomad").model.action_stats == ActionStats()
    ours, reference = [], []
    for k, ws in enumerate(TRAIN_SEEDS[:2]):
        ep = expert_episode(ws, k, 80, (24, 32))
        spacing = float(np.linalg.norm(np.diff(ep["position"], axis=0), axis=1).mean())  # as sim.collect
        for t in range(len(ep["position"]) - 8):
            for stats, out in ((SIM_ACTION_STATS, ours), (ActionStats(), reference)):
                out.append(compute_labels(ep["position"], ep["yaw"], t, t + 5, False,
                                          label_spec(spacing, action_stats=stats))["normalized_deltas"])
    ours, reference = np.array(ours), np.array(reference)
    assert np.mean(np.abs(ours) <= 1.0) >= 0.99 and np.abs(ours[..., 1]).max() <= 1.0
    assert np.all(ours.std(axis=(0, 1)) >= 3 * reference.std(axis=(0, 1))), (ours.std((0, 1)), reference.std((0, 1)))


def test_a_robot_driving_into_a_wall_turns_out_of_it_with_the_stuck_recovery():
    from nomad_jax.deployment import PROFILES
    from nomad_jax.runtime.recovery import StuckRecovery
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.world import Pose, World

    profile, layout = PROFILES["sim"], make_layout(3, 1, 2)
    room = layout.rooms[0]
    w = World(layout, (16, 16))

    def drive(recovery, ticks=80):
        """A policy that asks for full speed straight ahead every tick, from the room's centre facing north."""
        w.set_pose(Pose(room.center[0], room.center[1], np.pi / 2))
        w.reset_counters()
        sent = []
        for _ in range(ticks):
            v, om = profile.max_v, 0.0
            if recovery is not None:
                v, om = recovery.command(w.pose.xy, v, om, profile)
            sent.append((v, om))
            w.step(v, om)
        return w.pose, sent

    pressed, _ = drive(None)
    assert pressed.y < room.y1 and np.isclose(pressed.yaw, np.pi / 2)  # against the north wall, for good
    rec = StuckRecovery()
    freed, sent = drive(rec)
    assert rec.recoveries >= 1 and not rec.active
    assert np.linalg.norm(freed.xy - pressed.xy) > 0.5  # it drove off along or away from the wall
    turns = [i for i, (v, om) in enumerate(sent) if v == 0.0]
    assert len(turns) == rec.recoveries * rec.turn_ticks  # each event: turn_ticks ticks of turning in place
    assert all(sent[i][1] == profile.max_w for i in turns)  # no lean in the policy's turns: to the left
    w.close()


@pytest.mark.parametrize("target_deg", [70.0, -70.0, 180.0, 0.0])
def test_the_heading_scan_turns_once_and_back_to_the_heading_with_the_smallest_distance(target_deg):
    """`runtime.orient`: a full turn in place in equal steps, recording a distance per view, then the
    shorter way back to the best view's heading; the simulator's pose follows the commands."""
    from nomad_jax.deployment import PROFILES
    from nomad_jax.runtime.orient import HeadingScan, ticks_per_turn
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.world import Pose, World

    profile, layout = PROFILES["sim"], make_layout(3, 1, 2)
    room, start_yaw, target = layout.rooms[0], 0.3, np.radians(target_deg)
    w = World(layout, (16, 16))
    w.set_pose(Pose(room.center[0], room.center[1], start_yaw))
    scan, sent = HeadingScan(profile), []
    n = ticks_per_turn(profile)
    assert scan.n == n and abs(scan.w) <= profile.max_w and np.isclose(n * scan.w / profile.rate, 2 * np.pi)
    while (cmd := scan.command(None if not scan.scanning else
                               abs((w.pose.yaw - start_yaw - target + np.pi) % (2 * np.pi) - np.pi))) is not None:
        sent.append(cmd)
        w.step(*cmd)
        assert len(sent) <= n + n // 2 + 1
    off = (w.pose.yaw - start_yaw + np.pi) % (2 * np.pi) - np.pi
    assert abs((off - target + np.pi) % (2 * np.pi) - np.pi) <= np.pi / n + 1e-6  # the best of n views
    assert np.isclose(off, scan.best_offset_rad, atol=1e-6) and scan.done and len(scan.scores) == n
    assert all(v == 0.0 for v, _ in sent) and all(om == scan.w for _, om in sent[:n])
    back = sent[n:]  # the shorter way: at most half a turn, all one way
    assert len(back) <= n // 2 and len({om for _, om in back}) <= 1
    assert np.linalg.norm(w.pose.xy - np.asarray(room.center)) < 1e-9 and w.collisions == 0  # in place
    w.close()
    with pytest.raises(ValueError, match="finite predicted distance"):
        HeadingScan(profile).command(float("nan"))


def test_the_stuck_recovery_leaves_driving_and_turning_in_place_alone_and_follows_the_policys_lean():
    from nomad_jax.deployment import PROFILES
    from nomad_jax.runtime.recovery import StuckRecovery

    profile, rec = PROFILES["sim"], StuckRecovery(window=4, turn_ticks=2)
    for t in range(20):  # driving: 0.1 m a tick
        assert rec.command((0.1 * t, 0.0), 0.4, 0.1, profile) == (0.4, 0.1)
    for _ in range(20):  # turning in place where it stands: asked for, not stuck
        assert rec.command((0.0, 0.0), 0.05, 1.2, profile) == (0.05, 1.2)
    out = [rec.command((5.0, 5.0), 0.4, -0.1, profile) for _ in range(7)]  # pressed, leaning right
    assert out[:4] == [(0.4, -0.1)] * 4 and out[4:6] == [(0.0, -1.2)] * 2 and out[6] == (0.4, -0.1)
    assert rec.recoveries == 1
    out = [rec.command((5.0, 5.0), 0.4, 0.1, profile) for _ in range(5)]  # still there: on the same way
    assert out[4] == (0.0, -1.2) and rec.recoveries == 2
    with pytest.raises(ValueError, match="window"):
        StuckRecovery(window=0)
