"""docs/evaluation.md lists every metric an evaluation reports."""

from pathlib import Path


def test_every_reported_metric_is_documented(tiny_model):
    import numpy as np

    from nomad_jax.evaluation.evaluators import SamplingMetrics

    cfg, v = tiny_model
    doc = (Path(__file__).resolve().parents[1] / "docs" / "evaluation.md").read_text()
    rng, (h, w), n = np.random.default_rng(0), cfg.image_size, 6
    batch = {"obs": rng.integers(0, 255, (n, cfg.num_frames, h, w, 3), np.uint8),
             "goal": rng.integers(0, 255, (n, h, w, 3), np.uint8),
             "actions": rng.normal(size=(n, cfg.len_traj_pred, 2)).astype(np.float32),
             "goal_pos": rng.normal(size=(n, 2)).astype(np.float32), "distance": np.arange(n, dtype=np.int32),
             "action_mask": np.ones(n, bool), "goal_is_negative": np.zeros(n, bool),
             "dataset_index": np.zeros(n, np.int32)}
    batch["goal_actions"] = batch["actions"]
    m = SamplingMetrics(cfg)
    m.update(v, batch)
    names = set(m.result())
    assert len(names) >= 10
    documented = lambda k: f"`{k}`" in doc or f"`*_{k.split('_', 1)[1]}`" in doc or f", `{k}`" in doc  # noqa: E731
    missing = sorted(k for k in names - {"num_samples"} if not documented(k))
    assert not missing, missing
