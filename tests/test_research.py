"""The research tools: probes of a run's representations and distance head, the route probe, the
side-by-side comparison of benchmark reports."""

import json

import numpy as np

from nomad_jax.runtime.policy import Policy


def test_probe_reports_a_collapsed_encoder(tiny_run, capsys):
    """`research.probe` on a run: finite statistics; zeroing the observation encoder's last GroupNorm
    (every image -> the same features) reads as a feature std of 0."""
    import jax

    from nomad_jax.artifacts import restore_numpy
    from nomad_jax.training.batches import make_batches
    from nomad_jax.training.config import TrainConfig
    from research.probe import main, representation_stats

    assert main([str(tiny_run), "--split", "train", "--batch-size", "8"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["step"] == 4 and rep["obs_feature_std"] > 1e-3 and np.isfinite(rep["distance_corr"])
    tree, meta = restore_numpy(tiny_run)
    params = jax.tree.map(np.array, tree["ema_params"])
    obs = params["params"]["vision_encoder"]["obs_encoder"]
    norm = obs[max(k for k in obs if k.startswith("norm_"))]  # the ConvNet's last
    norm["scale"][:] = 0
    norm["bias"][:] = 0
    cfg = TrainConfig.from_dict(meta["train_config"])
    with make_batches(cfg, "train", False) as batches:
        stats = representation_stats(cfg.model, params, next(batches))
    assert stats["obs_feature_std"] == 0 and stats["goal_feature_std"] > 1e-3


def test_distance_probe_starts_at_the_mean_label():
    """`research.distance_probe --path full`: it predicts one distance per sample from the batch's current
    frame and goal, starting near the mean label (the head's bias, as `distance_bias_init`), and the
    prediction depends on the goal image."""
    import jax

    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.config import get_train_config
    from research.distance_probe import distance_fn

    cfg = get_train_config("tiny")
    batch = synthetic_batch(cfg, 4)
    init, apply = distance_fn("full", cfg.model, max_distance=20)
    params = init(jax.random.key(0), batch)
    predict = jax.jit(lambda b: apply(params, b, jax.random.key(1), False))
    d = np.asarray(predict(batch))
    assert d.shape == (4,) and np.all(np.abs(d - 10.0) < 3.0), d
    other = dict(batch, goal=batch["goal"][::-1])
    assert np.abs(np.asarray(predict(other)) - d).max() > 1e-6


def test_distance_probe_counts_the_head_units_that_died(tiny_model):
    """The probe's `head_units_alive`: a hidden layer whose units are all pushed below zero (here: a bias
    of -1e3) reads 0 live units, and then the prediction no longer depends on the input."""
    import jax
    import jax.numpy as jnp

    from nomad_jax.models.nomad import NoMaD
    from research.distance_probe import active_units

    cfg, v = tiny_model
    c = jnp.asarray(np.random.default_rng(5).normal(size=(6, cfg.encoding_size)), jnp.float32)
    count = jax.jit(lambda p: active_units(*NoMaD(cfg).apply(p, c, method=NoMaD.predict_distance,
                                                             capture_intermediates=True)))
    _, alive = count(v)
    assert [a.shape[0] for a in alive] == [cfg.encoding_size // 4, cfg.encoding_size // 16]
    assert all(int(a.sum()) > 0 for a in alive)
    head = v["params"]["dist_pred_net"]
    off = dict(head, network_2=dict(head["network_2"], bias=jnp.asarray(head["network_2"]["bias"]) - 1e3))
    pred, alive = count({"params": dict(v["params"], dist_pred_net=off)})
    assert int(alive[0].sum()) > 0 and int(alive[1].sum()) == 0
    assert np.ptp(np.asarray(pred)) == 0


def test_route_probe_replays_localisation_rules_and_scores_steering(tiny_model, tmp_path):
    """`research.route_probe`: a head whose distances grow with the node gap localises on the true node
    (and a window keeps a far false minimum out); steering scores a mirrored prediction as turning the
    wrong way; a recorded episode scores and draws (tiny weights: plumbing)."""
    from research.route_probe import replay, run, score, steering

    true = np.repeat(np.arange(6), 3)  # 18 ticks along 6 nodes
    good = 4.0 * np.abs(np.arange(6)[None] - true[:, None]) + 1.0
    assert np.array_equal(replay(good), true) and score(replay(good), true)["on_node"] == 1.0
    fooled = good.copy()
    fooled[:, 5] = 0.5  # the goal node always looks nearest
    assert replay(fooled, radius=1)[:10].tolist() == true[:10].tolist()  # out of the window until node 3
    assert score(replay(fooled, radius=8), true)["ahead_by_more_than_2"] > 0.4
    expert = np.zeros((4, 8, 2))
    expert[:, -1, 1] = [0.5, -0.5, 0.1, -0.4]
    good, mirrored = steering(0.8 * expert, expert), steering(-expert, expert)
    assert good["lateral_corr"] > 0.99 and good["turns_same_way"] == 1.0 and good["turn_ticks"] == 3
    assert mirrored["lateral_corr"] < -0.99 and mirrored["turns_same_way"] == 0.0

    cfg, v = tiny_model
    rep = run(Policy.from_variables(cfg, v, num_samples=1), tmp_path, benchmark="navigation-tiny", episodes=1,
              progress=False)
    loc = rep["localization"]["reference"]
    assert rep["ticks"] > 0 and 0 <= loc["on_node"] <= loc["within_1"] <= 1
    assert rep["steering"]["mean_abs_lateral_m"]["expert"] > 0
    assert (tmp_path / "distances_000.png").is_file() and (tmp_path / "report.json").is_file()


def _fake_report(path, successes, episodes=4):
    path.mkdir(parents=True)
    eps = [{"success": i < successes, "collisions": 1} for i in range(episodes)]
    path.joinpath("report.json").write_text(json.dumps(
        {"episodes": eps, "summary": {"spl": 0.5 * successes / episodes, "collisions_per_episode": 1.0}}))


def test_compare_counts_each_policys_successes_per_benchmark_and_block(tmp_path, capsys):
    from research.compare import main

    _fake_report(tmp_path / "a" / "bench0" / "navigation", 1)
    _fake_report(tmp_path / "a" / "bench1" / "exploration", 3)
    _fake_report(tmp_path / "b_bench0" / "navigation", 2)
    _fake_report(tmp_path / "e1" / "sim" / "exploration" / "checkpoint", 4)  # `eval --sim --worlds 1 --out e1`
    _fake_report(tmp_path / "e1" / "sim" / "exploration" / "expert", 1)
    out = tmp_path / "c.png"
    assert main([str(out), f"a={tmp_path / 'a'}", f"b={tmp_path / 'b_bench{block}'}", f"e={tmp_path / 'e{block}'}"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows["e"] == {"exploration, block 1": rows["e"]["exploration, block 1"]}
    assert rows["e"]["exploration, block 1"]["successes"] == 4  # the checkpoint's, not the expert's
    assert rows["a"]["navigation, block 0"]["successes"] == 1 and rows["a"]["exploration, block 1"]["successes"] == 3
    assert set(rows["b"]) == {"navigation, block 0"} and rows["b"]["navigation, block 0"]["spl"] == 0.25
    assert out.stat().st_size > 10_000
    assert main([str(tmp_path / "d.png"), f"none={tmp_path / 'missing'}"]) == 2
    assert "no benchmark report" in capsys.readouterr().err and not (tmp_path / "d.png").exists()
