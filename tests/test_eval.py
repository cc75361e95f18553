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


def test_learning_curve_draws_offline_and_closed_loop_metrics(tmp_path):
    """The curve of a run's metrics.jsonl records: drawn when it has an evaluation, nothing otherwise."""
    from nomad_jax.evaluation.pictures import learning_curve

    train_only = [{"step": s, "loss": 1.0 / s} for s in range(1, 5)]
    assert not learning_curve(tmp_path / "none.png", train_only, 32) and not (tmp_path / "none.png").exists()
    evals = [{"step": s, "dist_spearman (test)": s / 10, "diffusion_eval_loss (no masking) (test)": 1 / s,
              "sim navigation success_rate": s / 10, "sim navigation collisions_per_episode": 1.0} for s in (3, 6)]
    assert learning_curve(tmp_path / "curve.png", train_only + evals, 32)
    assert (tmp_path / "curve.png").stat().st_size > 10_000
