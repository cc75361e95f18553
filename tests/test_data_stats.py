"""`python -m nomad_jax.data.stats`: a dataset's action statistics from its poses, as the pipeline labels
them, cached beside it; a run takes them with `action_stats_from`."""

import json

import numpy as np
import pytest

from nomad_jax.config import ActionStats, get_model_config
from nomad_jax.data import stats
from nomad_jax.data.pipeline import DataConfig


@pytest.fixture
def dataset(minisim_tiny, tmp_path):
    """A copy of the small simulator dataset: the statistics' cache is written beside it."""
    import shutil

    return shutil.copytree(minisim_tiny, tmp_path / "minisim")


def deltas_by_hand(position, yaw, spacing, context=3, horizon=8):
    """Independently of the labels' code: each sample time's next waypoints rotated into the robot frame."""
    out = []
    for t in range(context, len(position) - horizon):
        c, s = np.cos(yaw[t]), np.sin(yaw[t])
        rel = (position[t + 1:t + horizon + 1] - position[t]) @ np.array([[c, -s], [s, c]])
        out.append(np.diff(np.vstack([[0.0, 0.0], rel / spacing]), axis=0))
    return np.concatenate(out)


def test_statistics_are_the_pipelines_action_deltas_and_are_cached(dataset, monkeypatch):
    from nomad_jax.data.registry import resolve

    spec = resolve(str(dataset))
    poses = list(stats.trajectory_poses(spec, "train"))
    want = np.concatenate([deltas_by_hand(p, y, spec.metric_waypoint_spacing) for p, y in poses])
    model = get_model_config("nomad")
    got = stats.dataset_statistics(str(dataset), model, DataConfig())
    assert got["samples"] == len(want) == 3 * (40 - 3 - 8) * 8
    np.testing.assert_allclose(got["min"], want.min(0), atol=1e-5)
    np.testing.assert_allclose(got["max"], want.max(0), atol=1e-5)
    np.testing.assert_allclose(got["mean"], want.mean(0), atol=1e-5)
    np.testing.assert_allclose(got["p99.5"], np.percentile(want, 99.5, axis=0), atol=1e-5)
    assert 0.5 < got["mean"][0] < 1.5 and abs(got["mean"][1]) < 0.3  # forward about one unit a step
    cache = json.loads((dataset / stats.CACHE_FILE).read_text())
    assert list(cache) == [got["fingerprint"]]
    monkeypatch.setattr(stats, "action_deltas", lambda *a, **k: pytest.fail("recomputed despite the cache"))
    assert stats.dataset_statistics(str(dataset), model, DataConfig()) == got
    monkeypatch.undo()
    other = stats.dataset_statistics(str(dataset), model, DataConfig(waypoint_spacing=2))  # other settings: another key
    assert other["fingerprint"] != got["fingerprint"] and other["samples"] < got["samples"]
    # the samples are the run's model's: a longer context starts them later, a longer horizon ends them sooner
    longer = stats.dataset_statistics(str(dataset), get_model_config("nomad", context_size=5, len_traj_pred=10),
                                     DataConfig())
    assert longer["samples"] == 3 * (40 - 5 - 10) * 10 and longer["fingerprint"] != got["fingerprint"]
    assert len(json.loads((dataset / stats.CACHE_FILE).read_text())) == 3


def test_the_range_is_the_outer_percentiles_widened_and_rounded_out():
    rng = np.random.default_rng(0)
    d = np.stack([rng.uniform(-0.3, 1.4, 200_000), rng.uniform(-1.0, 1.0, 200_000)], axis=1)
    r = stats.summarize(d)["action_stats"]
    lo, hi = np.percentile(d, 0.5, axis=0), np.percentile(d, 99.5, axis=0)
    pad = 0.1 * (hi - lo)
    for k in range(2):
        assert lo[k] - pad[k] - 0.05 < r["min"][k] <= lo[k] - pad[k] and hi[k] + pad[k] <= r["max"][k] < hi[k] + pad[k] + 0.05
        assert abs(r["min"][k] / 0.05 - round(r["min"][k] / 0.05)) < 1e-6
    assert r == {"min": [-0.5, -1.2], "max": [1.6, 1.2]}
    with pytest.raises(ValueError, match="no training sample"):
        stats.summarize(np.zeros((0, 2)))


def test_a_run_takes_a_datasets_statistics(dataset):
    from nomad_jax.training.batches import with_dataset_action_stats
    from nomad_jax.training.config import get_train_config

    cfg = get_train_config("tiny", action_stats_from=str(dataset))
    got = with_dataset_action_stats(cfg).model.action_stats
    assert got == stats.action_stats_of(str(dataset), cfg.model, cfg.data) != cfg.model.action_stats
    assert isinstance(got, ActionStats) and all(a < b for a, b in zip(got.min, got.max))
    assert with_dataset_action_stats(get_train_config("tiny")) == get_train_config("tiny")


def test_the_command_prints_each_datasets_statistics(dataset, capsys):
    assert stats.main([str(dataset), "--percentiles", "1", "99"]) == 0
    out = json.loads(capsys.readouterr().out)[str(dataset)]
    assert {"p1", "p99", "action_stats", "fingerprint"} <= set(out) and out["percentiles"] == [1.0, 99.0]
    with pytest.raises(SystemExit):
        stats.main([str(dataset), "--percentiles", "101"])
    assert stats.main(["no_such_dataset"]) == 2
    assert "unknown dataset 'no_such_dataset'" in capsys.readouterr().err
