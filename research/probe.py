"""python -m research.probe RUN [--step N] [--split test] [--weights params|ema_params]

Representation health of a run's checkpoint on one batch of its own data, as one JSON object: how much
the encoders' outputs vary across images (a collapsed encoder gives every image the same features, and
the distance head can then only predict the mean label), and how the distance head's predictions relate
to the labels. docs/results.md uses it to find where a run's encoder collapses.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from nomad_jax.cli import positive_int


def representation_stats(model_cfg, params, batch: dict) -> dict[str, float]:
    """Std over the batch (mean over channels) of the observation encoder's pooled features, the
    goal-fusion encoder's, and the context c_t (goal shown); the distance predictions' std and their
    Pearson correlation with `distance`."""
    feats, goal_feats, c, d = _outputs_fn(model_cfg)(params, batch["obs"], batch["goal"])
    d = np.asarray(d)
    labels = np.asarray(batch["distance"], np.float64)
    corr = float(np.corrcoef(d, labels)[0, 1]) if d.std() > 0 and labels.std() > 0 else float("nan")
    return {"obs_feature_std": float(feats.std(0).mean()), "goal_feature_std": float(goal_feats.std(0).mean()),
            "context_std": float(c.std(0).mean()), "distance_std": float(d.std()), "distance_mean": float(d.mean()),
            "distance_label_std": float(labels.std()), "distance_corr": corr}


@functools.lru_cache(maxsize=8)
def _outputs_fn(model_cfg):
    """(params, obs, goal) -> both encoders' features, c_t and the distance, as one program per model."""
    from nomad_jax.data.preprocess import to_model_input
    from nomad_jax.models.nomad import NoMaD

    model = NoMaD(model_cfg)

    @jax.jit
    def outputs(params, obs, goal):
        obs, goal = to_model_input(obs), to_model_input(goal)
        current = obs[:, -1]
        feats = model.apply(params, current, method=lambda m, x: m.vision_encoder.obs_encoder(x))
        fused = jnp.concatenate([current, goal], axis=-1)
        goal_feats = model.apply(params, fused, method=lambda m, x: m.vision_encoder.goal_encoder(x))
        c = model.apply(params, obs, goal, jnp.zeros((obs.shape[0],), bool), method=NoMaD.encode)
        return feats, goal_feats, c, model.apply(params, c, method=NoMaD.predict_distance)

    return outputs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.probe", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a training workdir")
    ap.add_argument("--step", type=positive_int, help="checkpoint step (default: the newest readable)")
    ap.add_argument("--split", default="test", choices=("train", "test"))
    ap.add_argument("--weights", default="ema_params", choices=("params", "ema_params"))
    ap.add_argument("--batch-size", type=positive_int, default=64)
    a = ap.parse_args(argv)
    from nomad_jax.artifacts import is_run_dir, restore_numpy, saved_steps
    from nomad_jax.training.batches import make_batches
    from nomad_jax.training.config import TrainConfig

    if not is_run_dir(a.run):
        print(f"error: {a.run} is not a training workdir (no checkpoints/)", file=sys.stderr)
        return 2
    tree, meta = restore_numpy(a.run, a.step)
    cfg = dataclasses.replace(TrainConfig.from_dict(meta["train_config"]), batch_size=a.batch_size)
    with make_batches(cfg, a.split, False) as batches:
        batch = jax.tree.map(np.asarray, next(batches))
    stats = representation_stats(cfg.model, tree[a.weights], batch)
    print(json.dumps({"step": a.step or max(saved_steps(a.run)), "split": a.split, "weights": a.weights, **stats}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
