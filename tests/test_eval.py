"""Evaluation: metric definitions on constructed cases, the eval CLI end to end."""

import json

import numpy as np
import pytest

from nomad_jax.evaluation import metrics as M


def test_perfect_prediction():
    a = np.cumsum(np.random.default_rng(0).normal(size=(5, 8, 2)), axis=1)
    mask = np.ones(5)
    out = M.action_metrics(a, a, mask, "uc")
    assert out["uc_action_loss"] == 0
    # cosines are 1 exactly; action_reduce divides by mean(mask) + 0.01 as the reference does
    assert out["uc_action_waypts_cos_sim"] == pytest.approx(1 / 1.01)
    assert out["uc_multi_action_waypts_cos_sim"] == pytest.approx(1 / 1.01)


def test_known_values():
    pred = np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    label = np.array([[[0.0, 1.0]], [[0.0, 2.0]]])
    mask = np.array([1.0, 0.0])
    out = M.action_metrics(pred, label, mask, "gc")
    assert out["gc_action_loss"] == pytest.approx(1.0 * 0.5 / (0.5 + 0.01))  # only sample 0 counts: mse 1
    assert out["gc_action_waypts_cos_sim"] == pytest.approx(0.0)  # orthogonal
    assert M.cosine(np.array([3.0, 4.0]), np.array([6.0, 8.0])) == pytest.approx(1.0)
    assert M.cosine(np.zeros(2), np.ones(2)) == 0.0


def test_distance_metrics():
    true = np.array([1, 2, 3, 4, 5])
    assert M.spearman(true * 2.0 + 1, true) == pytest.approx(1.0)
    assert M.spearman(-true, true) == pytest.approx(-1.0)
    assert M.closer_than_accuracy(true + 0.1, true) == 1.0
    assert M.closer_than_accuracy(np.array([2, 1, 3, 4, 5]), true) == pytest.approx(9 / 10)


def test_sample_spread():
    s = np.zeros((2, 4, 8, 2))
    assert M.sample_spread(s) == 0
    s[0, :, -1, 0] = [1, -1, 1, -1]
    assert M.sample_spread(s) == pytest.approx(0.5)


@pytest.mark.slow
def test_near_goal_travel_tells_a_stop_at_the_goal_from_driving_on():
    d = np.array([1, 2, 3, 5, 2])
    negative = np.array([False, False, False, False, True])
    goal = np.array([[1.0, 0], [2, 0], [3, 0], [5, 0], [9, 9]])
    steps = np.arange(1, 9)[None, :, None] * np.array([1.0, 0])
    drive_on = np.repeat(steps, 5, axis=0)
    stop = np.minimum(drive_on, goal[:, None, :])
    assert M.near_goal_travel(drive_on, goal, d, negative) == {"gc_near_goal_travel": 8.0, "near_goal_distance": 2.0}
    assert M.near_goal_travel(stop, goal, d, negative)["gc_near_goal_travel"] == pytest.approx(2.0)
    assert np.isnan(M.near_goal_travel(stop, goal, d, np.ones(5, bool))["gc_near_goal_travel"])


def test_eval_on_converted_reference(reference_dir, gnm_tiny_rlds, tmp_path):
    from nomad_jax.convert.__main__ import main as convert
    from nomad_jax.eval import main

    model = tmp_path / "nomad_random"
    assert convert(["torch", str(reference_dir / "nomad_random.pth"), str(model)]) == 0
    out = tmp_path / "eval"
    assert main(["--checkpoint", str(model), "--data", str(gnm_tiny_rlds), "--num-batches", "1",
                 "--batch-size", "4", "--pictures", "1", "--out", str(out)]) == 0
    full = json.loads((out / "report.json").read_text())
    assert full["config"].startswith("model directory") and full["goal_mask_prob"] == 0.5
    rep = full["offline"]["model"]
    names = ["uc_action_loss", "uc_action_waypts_cos_sim", "uc_multi_action_waypts_cos_sim", "gc_action_loss",
             "gc_action_waypts_cos_sim", "gc_multi_action_waypts_cos_sim", "gc_dist_loss",
             "diffusion_eval_loss (random masking)", "diffusion_eval_loss (no masking)",
             "diffusion_eval_loss (goal masking)", "dist_spearman", "dist_closer_than_accuracy", "uc_sample_spread"]
    for n in names:
        assert np.isfinite(rep[n]), n
    assert {"gc_near_goal_travel", "near_goal_distance"} <= set(rep)  # nan without a goal 1-3 steps ahead
    assert set(rep["per_dataset"]) == {str(gnm_tiny_rlds)}
    assert (out / "pictures_model" / "sample_0.png").stat().st_size > 10_000
    assert (out / "pictures_model" / "distance.png").is_file()


def test_eval_closed_loop_on_a_trained_run(tiny_run, tmp_path):
    from nomad_jax.eval import main

    out = tmp_path / "eval"
    assert main(["--checkpoint", str(tiny_run), "--num-batches", "1", "--batch-size", "4", "--pictures", "0",
                 "--sim", "navigation-tiny", "--sim-episodes", "1", "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["offline"]) == {"ema", "raw"}
    assert rep["config"] == "the run's saved config" and rep["data"]["max_goal_distance"] == 15
    loop = rep["closed_loop"]["navigation-tiny"]
    assert set(loop) == {"checkpoint", "expert", "random"} and loop["expert"]["success_rate"] == 1.0
    assert (out / "sim" / "navigation-tiny" / "checkpoint" / "episode_000.png").is_file()
    assert (out / "learning_curve.png").stat().st_size > 10_000  # the run's curves, from its metrics.jsonl
    assert not (out / "pictures_ema").exists()  # --pictures 0 (the other eval test draws them)


def test_eval_refuses_typos_before_any_work(tiny_run, tmp_path, capsys):
    """`--sim navigaton` used to run the whole offline evaluation, then fail without a report."""
    from nomad_jax.eval import main

    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tiny_run), "--sim", "navigaton", "--out", str(tmp_path / "e")])
    assert "invalid choice: 'navigaton'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tiny_run), "--num-batches", "0", "--out", str(tmp_path / "e")])
    assert not (tmp_path / "e").exists()
    assert main(["--checkpoint", str(tiny_run), "--out", str(tiny_run / "eval")]) == 2  # inside its input
    assert "overlaps the input" in capsys.readouterr().err and not (tiny_run / "eval").exists()


def test_probe_reports_a_collapsed_encoder(tiny_run, capsys):
    """`evaluation.probe` on a run: finite statistics; zeroing the observation encoder's last GroupNorm
    (every image -> the same features) reads as a feature std of 0."""
    import jax

    from nomad_jax.artifacts import restore_numpy
    from nomad_jax.evaluation.probe import main, representation_stats
    from nomad_jax.training.batches import make_batches
    from nomad_jax.training.config import TrainConfig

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
    """`evaluation.distance_probe --path full`: it predicts one distance per sample from the batch's current
    frame and goal, starting near the mean label (the head's bias, as `distance_bias_init`), and the
    prediction depends on the goal image."""
    import jax

    from nomad_jax.evaluation.distance_probe import distance_fn
    from nomad_jax.training.batches import synthetic_batch
    from nomad_jax.training.config import get_train_config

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

    from nomad_jax.evaluation.distance_probe import active_units
    from nomad_jax.models.nomad import NoMaD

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


def test_learning_curve_draws_offline_and_closed_loop_metrics(tmp_path):
    """The curve of a run's metrics.jsonl records: drawn when it has an evaluation, nothing otherwise."""
    from nomad_jax.evaluation.pictures import learning_curve

    train_only = [{"step": s, "loss": 1.0 / s} for s in range(1, 5)]
    assert not learning_curve(tmp_path / "none.png", train_only, 32) and not (tmp_path / "none.png").exists()
    evals = [{"step": s, "dist_spearman (test)": s / 10, "diffusion_eval_loss (no masking) (test)": 1 / s,
              "sim navigation success_rate": s / 10, "sim navigation collisions_per_episode": 1.0} for s in (3, 6)]
    assert learning_curve(tmp_path / "curve.png", train_only + evals, 32)
    assert (tmp_path / "curve.png").stat().st_size > 10_000
