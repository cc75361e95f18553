"""Robot runtime: topological navigation logic, the context queue, bad input, units end to end."""

import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import label_spec

from nomad_jax.deployment import DEPLOYMENTS, RobotProfile
from nomad_jax.runtime.controller import choose_waypoint, waypoint_to_command
from nomad_jax.runtime.policy import ContextQueue, Policy, choose_sample
from nomad_jax.runtime.topomap import TopoNavigator, localize, subgoal, window


def test_window_and_localisation_offset():
    assert window(0, 4, 20) == (0, 5) and window(10, 4, 20) == (6, 15) and window(18, 4, 20) == (14, 20)
    # distances of the window starting at node 6: the minimum at position 3 is map node 9, not node 3
    d = np.array([9.0, 7.0, 5.0, 1.0, 4.0, 6.0])
    assert localize(d, 6) == 9
    assert subgoal(d, 6, threshold=3.0) == 10  # within 3 steps of node 9: head for node 10
    assert subgoal(d, 6, threshold=0.5) == 9
    assert subgoal(np.array([5.0, 2.0]), 3, threshold=3.0) == 4  # never past the window's last node
    assert subgoal(d, 6, threshold=3.0, ahead=2) == 11 and subgoal(d, 6, threshold=3.0, ahead=5) == 11
    assert subgoal(d + 5.0, 6, threshold=3.0, ahead=2) == 9  # nowhere near a node: back to the closest ...
    assert subgoal(d + 5.0, 6, threshold=None, ahead=2) == 11  # ... or on past it regardless (the simulator's)
    with pytest.raises(ValueError, match=r"subgoal ahead must be in 1 ... radius \+ 1 = 3"):
        TopoNavigator(12, radius=2, ahead=4)  # past the window's last node


def test_navigator_advances_along_a_constructed_traversal():
    """The robot moves along a 12-node map; predicted distances = |node - true position| (+ noise)."""
    nav = TopoNavigator(12, radius=4, close_threshold=1.5)
    rng = np.random.default_rng(0)
    reached_at = None
    for tick, true_pos in enumerate(np.linspace(0, 11, 40)):
        nodes = nav.nodes()
        d = np.abs(np.array(nodes) - true_pos) + rng.uniform(0, 0.2, len(nodes))
        closest, sg, reached = nav.update(d)
        assert abs(closest - true_pos) <= 1.0
        assert sg in (closest, closest + 1)
        if reached and reached_at is None:
            reached_at = tick
    assert reached_at is not None and nav.closest == 11
    with pytest.raises(ValueError, match="expected"):
        nav.update(np.zeros(2))


def test_controller_reference_rule_and_limits():
    prof = RobotProfile(max_v=0.2, max_w=0.4, rate=4.0)
    assert waypoint_to_command(0.15, 0.0, prof) == (0.2, 0.0)  # 0.6 m/s clipped
    v, w = waypoint_to_command(0.02, 0.005, RobotProfile(max_v=0.2, max_w=2.0, rate=4.0))
    assert v == pytest.approx(0.08) and w == pytest.approx(np.arctan(0.25) * 4)
    assert waypoint_to_command(0.02, 0.005, prof)[1] == 0.4
    assert waypoint_to_command(0.0, 0.1, prof) == (0.0, 0.4)  # sideways: turn in place, clipped
    assert waypoint_to_command(-0.1, 0.0, prof)[0] == 0.0  # never backwards


def test_controller_turns_toward_a_waypoint_behind_and_keeps_the_reference_rule_ahead():
    prof = RobotProfile(max_v=10, max_w=10, rate=4.0)
    for dx, dy in ((0.3, 0.1), (0.05, -0.2), (1.0, 0.0), (0.2, 0.2)):  # ahead: the reference's atan rule
        assert waypoint_to_command(dx, dy, prof) == pytest.approx((dx * 4, math.atan(dy / dx) * 4))
    assert waypoint_to_command(-0.2, 0.05, prof)[1] > 2.0  # behind-left: turn left (atan would turn right)
    assert waypoint_to_command(-0.2, -0.05, prof)[1] < -2.0
    assert waypoint_to_command(-0.2, 0.05, prof)[0] == 0.0


def test_choose_waypoint_skips_a_turn_in_place():
    moving = np.stack([np.linspace(0.1, 0.8, 8), np.zeros(8)], -1)
    np.testing.assert_array_equal(choose_waypoint(moving, 2, 0.05), moving[2])  # the reference's pick
    turning = np.zeros((8, 2))
    turning[4:] = [[0.0, 0.08], [0.0, 0.16], [-0.02, 0.24], [-0.04, 0.3]]  # turns first, then leaves to the left
    np.testing.assert_array_equal(choose_waypoint(turning, 2, 0.05), turning[4])
    assert waypoint_to_command(*choose_waypoint(turning, 2, 0.05))[1] > 0
    assert waypoint_to_command(*turning[2]) == (0.0, 0.0)  # what waypoint 2 alone would command
    still = np.full((8, 2), 0.001)
    np.testing.assert_array_equal(choose_waypoint(still, 2, 0.05), still[-1])  # none far enough: the last
    np.testing.assert_array_equal(choose_waypoint(turning, 2, 0.0), turning[2])


def test_context_queue_keeps_training_spacing_at_camera_rate():
    """Frames at 9 Hz (the reference camera) give context frames ~0.25 s apart (the 4 Hz training data),
    not the last four camera frames 0.11 s apart as the reference deploys."""
    q = ContextQueue(4, 0.25, (16, 16))
    frame = np.zeros((120, 160, 3), np.uint8)
    for i in range(20):
        q.push(frame, i / 9)
        if i == 2:
            assert not q.ready
    assert q.ready
    targets = 19 / 9 - 0.25 * np.arange(3, -1, -1)  # each context frame is the camera frame nearest its slot
    np.testing.assert_allclose(q.times(), targets, atol=1 / 18 + 1e-9)
    assert np.diff(q.times()).min() > 0.2  # not the last four camera frames
    with pytest.raises(ValueError, match="not after"):
        q.push(frame, 0.5)


@pytest.fixture(scope="module")
def tiny_policy(tiny_model):
    cfg, v = tiny_model
    return Policy.from_variables(cfg, v, num_samples=4)


def test_bad_input_is_refused(tiny_policy):
    p = tiny_policy
    p.reset()
    with pytest.raises(RuntimeError, match="empty context"):
        p.explore()
    with pytest.raises(ValueError, match="uint8"):
        p.observe(np.zeros((120, 160, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        p.observe(np.zeros((120, 160), np.uint8))
    p.observe(np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(ValueError, match="at least one goal"):
        p.navigate([])
    frame = np.zeros((120, 160, 3), np.uint8)
    with pytest.raises(ValueError, match="one image; pass a list"):
        p.navigate(frame)
    with pytest.raises(ValueError, match="subgoal 3 is not one of the 2"):
        p.navigate([frame, frame], subgoal=3)
    for t in (float("inf"), float("nan")):  # inf used to lock the queue until reset()
        with pytest.raises(ValueError, match="finite"):
            p.observe(frame, t)
    for t in ("2.0", np.datetime64("2026-01-01"), [1.0], True):
        with pytest.raises(ValueError, match="frame time t must be a finite number of seconds"):
            p.observe(frame, t)
    p.observe(frame)  # still usable
    p.observe(frame, np.float32(p.time + 1))  # NumPy numbers are numbers
    cfg, graphs = p.config, p.graphs
    for kw, msg in (({"num_samples": 0}, "num_samples"), ({"waypoint_index": cfg.len_traj_pred}, "waypoint_index"),
                    ({"context_spacing_s": 0.0}, "context_spacing_s"), ({"min_waypoint_m": -1.0}, "min_waypoint_m")):
        with pytest.raises(ValueError, match=msg):
            Policy(graphs, **kw)


def test_an_empty_or_array_map_and_a_goal_off_the_map(tiny_policy):
    """`start(map_images=[])` is refused (it used to explore and drive); an (N, H, W, 3) array is a map as a
    list is; a goal node outside the map is refused where the navigator is made."""
    from nomad_jax.runtime import RobotLoop

    loop = RobotLoop(tiny_policy)
    with pytest.raises(ValueError, match="map_images is empty: a topological map needs at least one node"):
        loop.start(map_images=[])
    loop.start(map_images=np.zeros((3, 40, 50, 3), np.uint8))
    assert loop.nav.num_nodes == 3
    loop.observe(np.zeros((40, 50, 3), np.uint8))
    assert loop.tick().mode == "navigate"
    for goal in (10, -1, 1.5):
        with pytest.raises(ValueError, match="is not a node of this 3-node map"):
            TopoNavigator(3, goal=goal)
    assert TopoNavigator(3).goal == 2 and TopoNavigator(3, goal=1).goal == 1


def test_nan_odometry_does_not_trigger_the_stuck_recovery(caplog):
    """NaN odometry is no position: the policy's commands pass through (it used to count as stuck and spin
    at full turn rate), with one warning an episode."""
    from nomad_jax.deployment import PROFILES
    from nomad_jax.runtime.recovery import StuckRecovery

    r, prof = StuckRecovery(), PROFILES["sim"]
    for _ in range(20):
        assert r.command((float("nan"), 0.0), prof.max_v, 0.1, prof) == (prof.max_v, 0.1)
    assert r.recoveries == 0 and caplog.text.count("is not two finite numbers") == 1
    for _ in range(9):  # pressed against a wall: a real position that does not move
        v, w = r.command((1.0, 2.0), prof.max_v, 0.1, prof)
    assert (v, w) == (0.0, prof.max_w) and r.recoveries == 1
    assert r.command((float("nan"), 0.0), prof.max_v, 0.1, prof) == (0.0, prof.max_w)  # the turn goes on


def test_controller_stops_on_a_non_finite_waypoint_and_refuses_a_bad_profile(caplog):
    from nomad_jax.deployment import RobotProfile
    from nomad_jax.runtime.controller import waypoint_to_command

    for wp in ((float("nan"), 0.1), (0.2, float("inf"))):
        assert waypoint_to_command(*wp) == (0.0, 0.0)
    assert "non-finite waypoint" in caplog.text
    assert waypoint_to_command(0.05, 0.0) == (0.2, 0.0)
    with pytest.raises(ValueError, match="rate"):
        RobotProfile(rate=0)


def test_explore_and_navigate_outputs(tiny_policy):
    p = tiny_policy
    p.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        p.observe(rng.integers(0, 255, (90, 200, 3), np.uint8))  # any frame size: the shared crop applies
    out = p.explore()
    assert out.trajectories.shape == (4, 8, 2) and out.waypoint.shape == (2,)
    np.testing.assert_array_equal(out.waypoint, choose_waypoint(out.trajectories[out.chosen], 2, 0.05))
    goals = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(3)]
    nav = p.navigate(goals)
    assert nav.distances.shape == (3,) and 0 <= nav.subgoal < 3
    _, d = p.distances(goals)
    np.testing.assert_allclose(d, nav.distances, rtol=1e-5)
    c, d_pad = p.distances(goals, pad_to=5)  # padded to one compiled shape: same distances, real ones only
    assert c.shape[0] == 5 and d_pad.shape == (3,)
    np.testing.assert_allclose(d_pad, d, rtol=1e-5, atol=1e-6)


def test_noise_held_for_an_episode_gives_the_same_samples_for_the_same_view(tiny_policy):
    """`resample_noise=False`: one noise draw per episode, so the same view gives the same samples tick after
    tick (fresh noise every tick, the reference, gives others); `reset` draws anew for the next episode."""
    p, frame = tiny_policy, np.random.default_rng(1).integers(0, 255, (120, 160, 3), np.uint8)

    def two_ticks():
        p.reset()
        p.observe(frame)
        return p.explore().trajectories, p.explore().trajectories

    a, b = two_ticks()
    assert not np.allclose(a, b)
    p.reset(episode=7)  # an episode's seed: the same draws whatever was drawn before
    p.observe(frame)
    first = p.explore().trajectories
    p.reset(episode=7)
    p.observe(frame)
    np.testing.assert_array_equal(p.explore().trajectories, first)
    try:
        p.resample_noise = False
        c, d = two_ticks()
        np.testing.assert_array_equal(c, d)
        e, _ = two_ticks()
        assert not np.allclose(c, e)
    finally:
        p.resample_noise = True


def test_guided_samples_weigh_the_goal_shown_and_hidden_chains(tiny_model):
    """Classifier-free guidance (`JaxGraphs.sample_guided`): at guidance 1 the goal-shown chain, at 0 the
    goal-hidden one, at 2 the chain whose every step takes eps_hidden + 2 (eps_shown - eps_hidden) from
    the model's `predict_noise`; a policy guides toward a subgoal with its frames' hidden context, and
    graphs without a guided sampler (an export) refuse guidance at construction."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.diffusion import DDPM
    from nomad_jax.models.nomad import NoMaD
    from nomad_jax.runtime.graphs import JaxGraphs

    cfg, v = tiny_model
    g, rng = JaxGraphs(cfg, v), np.random.default_rng(0)
    shown, hidden = (jnp.asarray(rng.standard_normal((1, cfg.encoding_size)), jnp.float32) for _ in range(2))
    k = 3
    init = rng.standard_normal((k, cfg.len_traj_pred, 2)).astype(np.float32)
    z = rng.standard_normal((g.num_steps,) + init.shape).astype(np.float32)
    np.testing.assert_allclose(g.sample_guided(shown, hidden, 1.0, init, z), g.sample(shown, init, z), atol=1e-5)
    np.testing.assert_allclose(g.sample_guided(shown, hidden, 0.0, init, z), g.sample(hidden, init, z), atol=1e-5)
    model = NoMaD(cfg)

    def eps(x, t):
        e_s, e_h = (model.apply(v, x, jnp.broadcast_to(t, (k,)), jnp.broadcast_to(c, (k, c.shape[1])),
                                method=NoMaD.predict_noise) for c in (shown, hidden))
        return e_h + 2.0 * (e_s - e_h)

    want = jax.jit(lambda i, s: DDPM(cfg.num_diffusion_iters).sample(eps, i, s))(init, z)
    np.testing.assert_allclose(g.sample_guided(shown, hidden, 2.0, init, z), want, atol=1e-5)
    assert not np.allclose(want, g.sample(shown, init, z), atol=1e-3)  # guidance changes the samples

    policy, calls = Policy(JaxGraphs(cfg, v), num_samples=k, seed=1, guidance=2.0), []
    sample_guided = policy.graphs.sample_guided
    policy.graphs.sample_guided = lambda *a: (calls.append(a), sample_guided(*a))[1]
    goals = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(2)]
    out = policy.navigate(goals, rng.integers(0, 255, (120, 160, 3), np.uint8), subgoal=1)
    (got_shown, got_hidden, w, _, _), = calls
    c, _ = policy.distances(goals)
    tokens = policy.graphs.frame_tokens(policy.queue.frames())[None]
    np.testing.assert_allclose(got_shown, c[1:2], atol=1e-6)
    np.testing.assert_allclose(got_hidden, policy.graphs.undirected_context(tokens), atol=1e-5)
    assert w == 2.0 and out.trajectories.shape == (k, cfg.len_traj_pred, 2)
    no_guide = JaxGraphs(cfg, v)
    no_guide.guides = False
    with pytest.raises(ValueError, match="guidance=2.0 needs the guided sampler"):
        Policy(no_guide, guidance=2.0)
    with pytest.raises(ValueError, match="guidance must be a finite number"):
        Policy(g, guidance=float("nan"))


def test_weights_compiled_in_give_the_shared_programs_outputs(tiny_model):
    """`JaxGraphs(fold_weights=True)` (the CPU default: the weights compiled in as constants) gives every
    graph's outputs of the shared programs that take the weights as an argument, and after `update` the
    new weights' outputs, not the old ones'."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.runtime.graphs import JaxGraphs, fold_weights_default

    cfg, v = tiny_model
    assert fold_weights_default() == (jax.default_backend() == "cpu")
    rng = np.random.default_rng(2)
    h, w = cfg.image_size
    obs = rng.integers(0, 255, (1, cfg.num_frames, h, w, 3), np.uint8)
    goals = rng.integers(0, 255, (2, h, w, 3), np.uint8)
    mask = np.array([False, True])
    init = rng.standard_normal((3, cfg.len_traj_pred, 2)).astype(np.float32)
    shown, hidden = (jnp.asarray(rng.standard_normal((1, cfg.encoding_size)), jnp.float32) for _ in range(2))

    def outputs(g):
        z = rng.standard_normal((g.num_steps,) + init.shape).astype(np.float32)
        tokens = g.frame_tokens(obs[0])[None]
        c, d = g.encode(obs, goals, mask)
        ct, dt = g.encode_tokens(tokens, obs[:, -1], goals, mask)
        return [np.asarray(x) for x in (tokens, c, d, ct, dt, g.undirected_context(tokens), g.sample(shown, init, z),
                                        g.sample_guided(shown, hidden, 2.0, init, z), g.explore(obs, init, z),
                                        g.explore_tokens(tokens, init, z))]

    folded, shared = JaxGraphs(cfg, v, fold_weights=True), JaxGraphs(cfg, v, fold_weights=False)
    assert folded.params is None and shared.params is not None
    state = rng.bit_generator.state
    before = outputs(folded)
    rng.bit_generator.state = state
    for a, b in zip(before, outputs(shared)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    changed = jax.tree.map(lambda x: x * 1.5, v)
    for g in (folded, shared):
        g.update(changed)
    assert folded.weights_version == shared.weights_version == 1
    z = rng.standard_normal((folded.num_steps,) + init.shape).astype(np.float32)
    after = [(g.frame_tokens(obs[0]), g.sample(shown, init, z)) for g in (folded, shared)]
    for a, b in zip(*after):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert not np.allclose(after[0][0], before[0][0], atol=1e-3)  # the new weights, not the compiled-in old ones


def test_each_camera_frame_is_encoded_once_and_ticks_match_the_whole_encoder(tiny_model):
    """Tick by tick with a new frame each (a robot's steady state), a policy that keeps each frame's
    observation token encodes only the new frame, and its explore and navigate outputs equal those of a
    policy encoding every context frame each tick; new weights drop the kept tokens."""
    import jax

    from nomad_jax.runtime.graphs import JaxGraphs

    cfg, v = tiny_model
    cached, whole = (Policy(JaxGraphs(cfg, v), num_samples=4, seed=3) for _ in range(2))
    whole.graphs.caches_frames = False
    encoded = []
    frame_tokens = cached.graphs.frame_tokens
    cached.graphs.frame_tokens = lambda f: (encoded.append(len(f)), frame_tokens(f))[1]
    rng = np.random.default_rng(5)
    goals = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(3)]
    for tick in range(7):
        frame = rng.integers(0, 255, (120, 160, 3), np.uint8)
        before = len(encoded)
        outs = [(p.explore(frame), p.navigate(goals)) for p in (cached, whole)]
        assert len(encoded) - before == 1  # the new frame only, also at the start (the repeated slots)
        (e1, n1), (e2, n2) = outs
        np.testing.assert_allclose(e1.trajectories, e2.trajectories, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(n1.distances, n2.distances, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(n1.trajectories, n2.trajectories, rtol=1e-5, atol=1e-5)
    changed = jax.tree.map(lambda x: x * 1.5, v)
    for p in (cached, whole):
        p.graphs.update(changed)
    np.testing.assert_allclose(cached.explore().trajectories, whole.explore().trajectories, rtol=1e-5, atol=1e-5)


def test_goal_images_are_resized_once_and_again_after_a_change_in_place(tiny_policy, monkeypatch):
    """A map's goal frames come back every tick: each distinct frame is cropped and resized once, and a
    frame whose pixels change in place is resized again (its distance is the fresh frame's)."""
    import nomad_jax.runtime.policy as policy_module

    resized = []
    resize = policy_module.crop_and_resize
    monkeypatch.setattr(policy_module, "crop_and_resize", lambda f, size: (resized.append(1), resize(f, size))[1])
    rng = np.random.default_rng(9)
    tiny_policy.reset()
    for _ in range(4):
        tiny_policy.observe(rng.integers(0, 255, (120, 160, 3), np.uint8))
    goals = [rng.integers(0, 255, (120, 160, 3), np.uint8) for _ in range(3)]
    before = len(resized)
    _, d1 = tiny_policy.distances(goals)
    _, d2 = tiny_policy.distances(goals)
    assert len(resized) - before == 3 and np.array_equal(d1, d2)
    goals[1][:] = rng.integers(0, 255, (120, 160, 3), np.uint8)  # the same array, new pixels
    _, d3 = tiny_policy.distances(goals)
    assert len(resized) - before == 4
    _, fresh = tiny_policy.distances([g.copy() for g in goals])
    np.testing.assert_array_equal(d3, fresh)
    assert d3[1] != d1[1] and d3[0] == d1[0]


def test_medoid_choice_ignores_an_outlier():
    t = np.zeros((6, 8, 2))
    t[:, :, 0] = np.linspace(0.1, 0.8, 8)
    t[0, :, 0] += 5.0  # sample 0 (the reference's pick) is a stray
    t[1:, :, 1] += np.array([-0.02, 0.01, 0.0, 0.02, -0.01])[:, None]
    assert choose_sample(t) == 3


def test_units_from_dataset_poses_to_command(reference_dir):
    """Dataset poses -> labels (dataset units) -> the model's target space -> back to metres -> command:
    a policy that outputs the label exactly drives toward where the robot really went."""
    import pickle

    from nomad_jax.actions import normalized_to_positions, to_metres, to_robot_frame
    from nomad_jax.data.labels import compute_labels

    with open(reference_dir / "gnm_tiny" / "data" / "traj_0_0" / "traj_data.pkl", "rb") as f:
        traj = pickle.load(f)
    t = 10
    lab = compute_labels(traj["position"], traj["yaw"], t, t + 5, False, label_spec(0.25))
    metres = to_metres(normalized_to_positions(lab["normalized_deltas"].astype(np.float64)), 0.25)
    truth = to_robot_frame(traj["position"][t + 1:t + 9], traj["position"][t], traj["yaw"][t])
    np.testing.assert_allclose(metres, truth, atol=1e-4)
    v, w = waypoint_to_command(*metres[2], RobotProfile(max_v=10, max_w=10))
    assert v == pytest.approx(truth[2, 0] * 4, rel=1e-3)
    assert np.sign(w) == np.sign(truth[2, 1]) or abs(truth[2, 1]) < 1e-3


def test_runtime_imports_without_torch_or_tensorflow():
    code = ("import sys, nomad_jax.runtime; bad = [m for m in ('torch', 'tensorflow') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_runtime_drives_the_simulator_benchmark(tiny_model, tmp_path):
    """The benchmark runs the robot runtime end to end (random tiny weights: plumbing, not skill)."""
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.benchmark import run_benchmark

    cfg, v = tiny_model
    policy = NoMaDSimPolicy(Policy.from_variables(cfg, v, num_samples=2), DEPLOYMENTS["sim"])
    for name in ("navigation-tiny", "exploration-tiny"):
        rep = run_benchmark(name, policy, tmp_path / name, episodes=1, progress=False)
        ep = rep["episodes"][0]
        assert ep["ticks"] > 0 and ep["collisions"] >= 0 and (tmp_path / name / "episode_000.png").is_file()
    # exploration's episodes say what the explorer did: a mode for every tick, the graph it grew
    assert sum(ep["modes"].values()) == ep["ticks"] and set(ep["modes"]) <= {"explore", "frontier", "goal"}
    assert 1 <= ep["graph_nodes"] <= ep["ticks"] and ep["graph_loops"] >= 0 and "recoveries" not in ep


def test_stop_at_goal_stops_the_robot_while_it_is_localised_at_the_goal_node(tiny_model):
    """`stop_at_goal` (the reference's navigate.py and the ROS 2 node): zero velocity while the closest node
    is the goal; before that, and without it, the policy's command."""
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.policies import Task
    from nomad_jax.sim.world import Pose

    class Ahead(_ShapeRecorder):  # every sample: the largest step straight ahead
        def sample(self, context, *noise):
            return np.tile(np.array([1.0, 0.0], np.float32), (2, cfg.len_traj_pred, 1))

    cfg, v = tiny_model
    images = [np.full((24, 32, 3), 10 * i, np.uint8) for i in range(4)]
    map_xy = np.stack([np.arange(4) * 0.4, np.zeros(4)], axis=1)
    frame = np.zeros((24, 32, 3), np.uint8)
    commands = {}
    for stop in (True, False):
        policy = Policy.from_variables(cfg, v, num_samples=2)
        policy.graphs = Ahead(policy.graphs)
        sim = NoMaDSimPolicy(policy, DEPLOYMENTS["sim"], localize="oracle", radius=1, stop_at_goal=stop)
        sim.reset(Task("navigation", images[-1], images, 0.25, map_xy=map_xy))
        commands[stop] = [sim.act(frame, Pose(x, 0.0, 0.0)) for x in (0.0, 0.8, 1.2, 1.2)]
        assert sim.localised_node == 3 and sim.settings()["stop_at_goal"] is stop
    assert all(v > 0 for v, _ in commands[True][:2])  # on the route: the policy drives
    assert commands[True][2:] == [(0.0, 0.0)] * 2  # localised at the goal node (3): stopped
    assert all(v > 0 for v, _ in commands[False])  # without it the policy drives on past the goal


def test_orient_scans_the_start_with_the_distance_head_before_the_route_is_driven(tiny_model):
    """`orient` (runtime.orient): a route's first ticks turn in place, each reading the distance to the
    first subgoal; then the policy drives from a context of the view it faces (not the turn's), and the
    next route scans again."""
    from nomad_jax.runtime.orient import ticks_per_turn
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.policies import Task
    from nomad_jax.sim.world import Pose

    class Ahead(_ShapeRecorder):
        def sample(self, context, *noise):
            return np.tile(np.array([1.0, 0.0], np.float32), (2, cfg.len_traj_pred, 1))

    cfg, v = tiny_model
    images = [np.full((24, 32, 3), 10 * i, np.uint8) for i in range(4)]
    policy = Policy.from_variables(cfg, v, num_samples=2)
    policy.graphs = Ahead(policy.graphs)
    sim = NoMaDSimPolicy(policy, DEPLOYMENTS["sim"], radius=1, orient=True)
    n = ticks_per_turn(sim.deployment.profile)
    rng = np.random.default_rng(0)
    for _ in range(2):
        sim.reset(Task("navigation", images[-1], images, 0.25))
        encodes = len(policy.graphs.shapes)
        cmds, held = [], []
        for _ in range(2 * n):
            cmds.append(sim.act(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), Pose(0.0, 0.0, 0.0)))
            held.append(len(policy.queue.buf))
        turning = next(i for i, (v, _) in enumerate(cmds) if v > 0)
        assert held[turning - 1] > 1 and held[turning] == 1  # the route starts with its first view alone
        assert n <= turning <= n + n // 2 and all(v == 0.0 and w != 0.0 for v, w in cmds[:turning])
        assert len(policy.graphs.shapes) - encodes == n + (2 * n - turning)  # a distance a scan tick, then the route's
        assert sim.episode_stats()["orient_offset_deg"] is not None and sim.settings()["orient"] is True
    assert NoMaDSimPolicy(policy).settings()["orient"] is False


def test_oracle_localisation_follows_the_true_position_and_heads_for_the_next_node(tiny_model):
    """`localize="oracle"` (the diagnostic that leaves only the action head to the model): the robot
    localises to the window's map node nearest to its true position and samples toward the node after it."""
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.benchmark import load_policy
    from nomad_jax.sim.policies import Task
    from nomad_jax.sim.world import Pose

    cfg, v = tiny_model
    policy = Policy.from_variables(cfg, v, num_samples=2)
    heads = []
    toward = policy.toward
    policy.toward = lambda c, d, sg: heads.append((sg, len(d))) or toward(c, d, sg)
    sim = NoMaDSimPolicy(policy, radius=2, localize="oracle", subgoal_ahead=1)  # the reference's next node
    images = [np.full((24, 32, 3), 10 * i, np.uint8) for i in range(8)]
    map_xy = np.stack([np.arange(8) * 0.4, np.zeros(8)], axis=1)  # a straight route, a node every 0.4 m
    sim.reset(Task("navigation", images[-1], images, 0.25, map_xy=map_xy))
    frame = np.zeros((24, 32, 3), np.uint8)
    for x, node in [(0.0, 0), (0.5, 1), (1.3, 3), (2.9, 6)]:  # the window bounds a jump: 7 is nearer
        sim.act(frame, Pose(x, 0.05, 0.0))
        start = sim.loop.nav.nodes().start
        assert sim.localised_node == node and start + heads[-1][0] == node + 1, (x, sim.localised_node, heads[-1])
    sim.act(frame, Pose(2.8, 0.0, 0.0))
    assert sim.localised_node == 7 and sim.loop.nav.nodes().start + heads[-1][0] == 7  # the goal: no node after it
    with pytest.raises(ValueError, match="map node positions"):
        sim.reset(Task("navigation", images[-1], images, 0.25))
    with pytest.raises(ValueError, match="--localize oracle"):
        load_policy("expert", localize="oracle")
    with pytest.raises(ValueError, match="--subgoal-ahead: for a checkpoint"):
        load_policy("expert", subgoal_ahead=2)
    # Two nodes ahead: the same localisation, the subgoal one node further (the goal at most).
    sim = NoMaDSimPolicy(policy, radius=2, localize="oracle", subgoal_ahead=2)
    sim.reset(Task("navigation", images[-1], images, 0.25, map_xy=map_xy))
    for x, node in [(0.0, 0), (0.5, 1), (1.3, 3), (2.5, 6)]:
        sim.act(frame, Pose(x, 0.05, 0.0))
        assert sim.localised_node == node and sim.loop.nav.nodes().start + heads[-1][0] == min(node + 2, 7)


class _ShapeRecorder:
    """A graphs backend around another one that records the goal-candidate shape of every encode."""

    def __init__(self, inner):
        self.inner, self.shapes = inner, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def encode(self, obs, goals, goal_mask):
        self.shapes.append(np.shape(goals))
        return self.inner.encode(obs, goals, goal_mask)

    def encode_tokens(self, tokens, current, goals, goal_mask):
        self.shapes.append(np.shape(goals))
        return self.inner.encode_tokens(tokens, current, goals, goal_mask)


def test_a_whole_route_runs_through_one_encoder_shape(tiny_model, tmp_path):
    """Navigation ticks (the simulator adapter; the ROS 2 node runs the same `Policy.navigate_map`) pad
    every localisation window to `TopoNavigator.max_nodes`: one compiled encoder shape for the route."""
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.benchmark import run_benchmark

    cfg, v = tiny_model
    policy = Policy.from_variables(cfg, v, num_samples=2)
    policy.graphs = rec = _ShapeRecorder(policy.graphs)
    sim = NoMaDSimPolicy(policy, DEPLOYMENTS["sim"], radius=1)
    rep = run_benchmark("navigation-tiny", sim, tmp_path, episodes=1, progress=False)
    ep = rep["episodes"][0]
    assert rep["deployment"] == {"radius": 1, "close_threshold": None, "subgoal_ahead": 2, "detect_threshold": 4.0,
                                 "goal_hold": 0, "revisit": 0, "stop_at_goal": False, "localize": "model",
                                 "seed": 0, "resample_noise": True, "guidance": 1.0, "recovery": False,
                                 "orient": False, "profile": {"max_v": 0.4, "max_w": 1.2, "rate": 4.0}
                                 }  # what the numbers were driven with
    h, w = cfg.image_size
    assert ep["ticks"] > 3 and len(rec.shapes) == ep["ticks"]
    assert set(rec.shapes) == {(sim.loop.nav.max_nodes, h, w, 3)}


def _walk(graph, positions):
    """Drives the graph with 'true' temporal distances: frames are 1-D positions, d = |a - b|."""
    for x in positions:
        cand = graph.candidates()
        graph.update(np.array(x), [abs(x - float(graph.frames[n])) for n in cand])


def test_exploration_graph_grows_closes_loops_and_picks_the_frontier():
    from nomad_jax.runtime.exploration import ExplorationGraph

    g = ExplorationGraph(new_node_distance=6.0, merge_distance=2.0, patience=5)
    _walk(g, range(0, 21))  # out: nodes at 0, 7, 14 (a new node only beyond 6 steps from all compared)
    assert [float(f) for f in g.frames] == [0, 7, 14] and g.current == 2
    assert {n: sorted(e) for n, e in g.edges.items()} == {0: [1], 1: [0, 2], 2: [1]}
    _walk(g, range(20, -1, -1))  # back: re-localised at 7 then 0, no duplicate nodes
    assert len(g) == 3 and g.current == 0 and g.visits == [2, 2, 1]
    assert g.exhausted and g.frontier() == 2  # the unvisited dead end
    assert g.path(0, 2) == [0, 1, 2]
    g.arrived(2)
    assert g.current == 2 and not g.exhausted and g.frontier() == 0
    with pytest.raises(ValueError, match="expected 3 distances"):
        g.update(np.array(0.0), [1.0])


def test_exploration_graph_links_a_loop_closure():
    from nomad_jax.runtime.exploration import ExplorationGraph

    g = ExplorationGraph(max_candidates=8)
    _walk(g, [0, 7, 14, 21])
    _walk(g, [1])  # node 0 is 3 hops away but still a candidate: the loop closes with an edge 3-0
    assert g.current == 0 and 3 in g.edges[0]


def test_exploration_graph_compares_older_nodes_in_turn_so_a_far_loop_closes():
    from nomad_jax.runtime.exploration import ExplorationGraph

    graphs = {r: ExplorationGraph(max_candidates=4, revisit=r) for r in (0, 2)}
    for g in graphs.values():
        _walk(g, range(0, 71))  # nodes at 0, 7, ..., 70; node 0 is 10 hops from the end
        _walk(g, [1] * 8)  # back at the start along another way
    plain, revisit = graphs[0], graphs[2]
    assert len(plain) == len(revisit) == 12  # both first take the place for a new node (its neighbours are far)
    assert 0 not in plain.edges[plain.current]  # the neighbourhood alone never sees node 0 again
    assert 0 in revisit.edges[11] and revisit.visits[0] == 2  # the older nodes' turn came: the loop closed
    seen = set()
    for _ in range(6):
        cand = revisit.candidates()
        assert len(cand) == 4 and len(set(cand)) == 4
        seen |= set(cand)
        revisit.update(np.array(1.0), [abs(1.0 - float(revisit.frames[n])) for n in cand])
    assert seen == set(range(12))  # every node is compared within a few ticks
    with pytest.raises(ValueError, match="revisit must be in 0 ... max_candidates - 1"):
        ExplorationGraph(max_candidates=4, revisit=4)


class _LinePolicy:
    """A policy double on a 1-D corridor: frames are positions, predicted distance = |a - b|, contexts the
    candidates' positions (padded rows kept, as Policy's); `toward` returns the index it was asked to head
    for, so the Explorer's decisions are visible."""

    def __init__(self):
        self.pos, self.pads = 0.0, []

    def observe(self, frame, t):
        self.pos = float(frame)

    def distances(self, images, pad_to=None):
        self.pads.append(pad_to)
        m, images = len(images), list(images) + [images[-1]] * max(0, (pad_to or 0) - len(images))
        return np.array([float(im) for im in images]), np.array([abs(self.pos - float(im)) for im in images[:m]])

    def toward(self, contexts, distances, subgoal):
        """Policy.toward's contract: `subgoal` indexes `distances`, whose rows are the contexts' first."""
        assert 0 <= subgoal < len(distances) and np.array_equal(np.abs(self.pos - contexts[:len(distances)]), distances)
        return ("toward", subgoal)

    def explore(self):
        return ("explore", None)


def test_explorer_returns_to_the_frontier_then_takes_the_goal():
    from nomad_jax.runtime.exploration import ExplorationGraph, Explorer

    ex = Explorer(_LinePolicy(), ExplorationGraph(patience=8), detect_threshold=3.0, radius=2)

    def step(x, goal):
        ex.policy.observe(np.array(float(x)), None)
        return ex.tick(np.array(float(x)), goal)

    far_goal = np.array(100.0)
    modes = [step(x, far_goal)[1] for x in range(0, 15)]
    assert set(modes) == {"explore"} and len(ex.graph) == 3  # nodes at 0, 7, 14; steady progress
    modes = [step(14, far_goal)[1] for i in range(8)]  # stuck: patience runs out
    assert modes[:-1] == ["explore"] * 7 and modes[-1] == "frontier" and ex.route == [2, 1, 0]
    out, mode = step(10, far_goal)
    assert mode == "frontier" and out[0] == "toward"
    assert ex.policy.pads[-2:] == [1 + ex.nav.max_nodes] * 2  # route ticks: goal + one padded window shape
    out, mode = step(7, far_goal)  # on route node 1: its successor, the window's last node, is the subgoal
    assert mode == "frontier" and out == ("toward", 1 + 2)  # context row 3: the goal's row comes first
    out, mode = step(0, far_goal)  # at the frontier node: back to exploring from there
    assert mode == "explore" and ex.route is None and ex.graph.current == 0
    out, mode = step(-3, np.array(-5.0))  # the goal image is predicted 2 steps away
    assert mode == "goal" and out == ("toward", 0)


def test_explorer_keeps_heading_for_the_goal_for_goal_hold_ticks_after_a_detection():
    from nomad_jax.runtime.exploration import ExplorationGraph, Explorer

    goal = np.array(10.0)
    for hold, expected in ((0, ["explore", "goal"] + ["explore"] * 4), (3, ["explore", "goal"] + ["goal"] * 3 + ["explore"])):
        ex = Explorer(_LinePolicy(), ExplorationGraph(), detect_threshold=3.0, goal_hold=hold)
        modes = []
        for x in (0, 8, 4, 4, 4, 4):  # one view 2 steps from the goal, then the robot turns away (6 steps)
            ex.policy.observe(np.array(float(x)), None)
            modes.append(ex.tick(np.array(float(x)), goal)[1])
        assert modes == expected, hold
    with pytest.raises(ValueError, match="goal_hold must be >= 0"):
        Explorer(_LinePolicy(), goal_hold=-1)
