"""python -m research.distance_probe --path {full,goal_encoder,convnet} [--steps N] [KEY=VALUE ...]

A learning-speed experiment for the distance head alone (docs/results.md, "Which part learns distance"):
trains only the temporal-distance objective (goal always shown, MSE, the mean label added to the head's
initial output bias)
on the `sim` preset's data for `--steps` AdamW steps (warmup 100, cosine), and prints one JSON line every
100 steps with the rank correlation of predicted and true distance on 8 test batches (held-out worlds).

--path full          NoMaD's encoder as configured (context + goal-fusion EfficientNets, transformer,
                     readout) and its distance head;
--path goal_encoder  only the goal-fusion EfficientNet (current frame + goal on channels) -> Dense ->
                     the same head: the path without the context tokens and the transformer;
--path convnet       the `convnet` backbone (models.convnet: 4 stride-2 convs, GroupNorm, ReLU) in place of
                     that EfficientNet.

KEY=VALUE overrides the model config (e.g. readout=goal num_layers=0 transformer_dropout=0.0).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nomad_jax.cli import parse_overrides, positive_int
from nomad_jax.config import INIT_SCHEMES


class GoalPath(nn.Module):
    """(current, goal) (B, H, W, 3) each -> distance (B,), through the goal-fusion encoder only."""

    config: object
    convnet: bool = False

    @nn.compact
    def __call__(self, current, goal, train: bool = False):
        from nomad_jax.models.nomad import DistanceHead
        from nomad_jax.models.vision_encoder import backbone

        cfg = self.config
        x = jnp.concatenate([current, goal], axis=-1)
        x = backbone(dataclasses.replace(cfg, backbone="convnet" if self.convnet else "efficientnet"))(x, train)
        head = DistanceHead(cfg.encoding_size, cfg.distance_negative_slope, name="dist_pred_net")  # as in NoMaD
        return head(nn.Dense(cfg.encoding_size)(x))


def distance_fn(path: str, model_cfg, max_distance: int, init_scheme: str = "torch"):
    """(init(key, batch) -> params, apply(params, batch, rng, train, capture=False) -> predicted distance
    (B,), with `capture`: (prediction, Flax's captured intermediates)).
    `init_scheme`: how `--path full` draws NoMaD's weights (`init_variables`, as training does); the other
    paths always use Flax's defaults."""
    from nomad_jax.data.preprocess import to_model_input
    from nomad_jax.models.nomad import NoMaD, init_variables

    def with_bias(params):  # the mean label added to the head's initial bias (near distance_bias_init's start)
        return jax.tree_util.tree_map_with_path(
            lambda p, x: x + max_distance / 2 if "network_4" in jax.tree_util.keystr(p) and
            jax.tree_util.keystr(p).endswith("['bias']") else x, params)

    if path == "full":
        model = NoMaD(model_cfg)

        def apply(params, batch, rng, train, capture=False):
            obs, goal = to_model_input(batch["obs"]), to_model_input(batch["goal"])
            shown = jnp.zeros((obs.shape[0],), bool)
            c = model.apply(params, obs, goal, shown, train, method=NoMaD.encode, rngs={"dropout": rng})
            return model.apply(params, c, method=NoMaD.predict_distance, capture_intermediates=capture)

        def init(key, batch):
            return with_bias(init_variables(model_cfg, 0, init_scheme))  # seed 0, as a fresh `sim` run

        return init, apply
    module = GoalPath(model_cfg, convnet=path == "convnet")

    def apply(params, batch, rng, train, capture=False):
        current, goal = to_model_input(batch["obs"][:, -1]), to_model_input(batch["goal"])
        return module.apply(params, current, goal, train, rngs={"dropout": rng}, capture_intermediates=capture)

    def init(key, batch):
        current, goal = to_model_input(batch["obs"][:, -1]), to_model_input(batch["goal"])
        return with_bias(module.init(key, current, goal))

    return init, apply


def active_units(prediction, state) -> tuple[jax.Array, list[jax.Array]]:
    """(prediction, per hidden layer of the distance head: which units are positive for some sample (U,)).
    A layer with no live unit gives the same distance for every input (ReLU units pushed below zero for
    the whole batch get no gradient again). `state`: what `apply(..., capture=True)` captured; both paths
    name the head `dist_pred_net`."""
    head = state["intermediates"]["dist_pred_net"]
    return prediction, [jnp.any(head[k]["__call__"][0] > 0, axis=0) for k in ("network_0", "network_2")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m research.distance_probe", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--path", required=True, choices=("full", "goal_encoder", "convnet"))
    ap.add_argument("--steps", type=positive_int, default=300)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--init", choices=INIT_SCHEMES,
                    help="--path full: how fresh weights are drawn (default: the sim preset's init_scheme)")
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="model config overrides")
    a = ap.parse_args(argv)
    from scipy.stats import spearmanr

    from nomad_jax.training.batches import ensure_default_data, make_batches
    from nomad_jax.training.config import apply_overrides, get_train_config
    from nomad_jax.training.state import lr_schedule

    try:
        cfg = get_train_config("sim")
        cfg = apply_overrides(cfg, {f"model.{k}": v for k, v in parse_overrides(a.overrides).items()})
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ensure_default_data(cfg)
    scheme = a.init or cfg.init_scheme
    init, apply = distance_fn(a.path, cfg.model, cfg.data.max_goal_distance, scheme)
    schedule = lr_schedule(dataclasses.replace(cfg, lr=a.lr, warmup_steps=100, steps=a.steps))
    tx = optax.adamw(schedule, weight_decay=cfg.weight_decay)

    def loss(params, batch, rng):
        return jnp.mean((apply(params, batch, rng, True) - batch["distance"]) ** 2)

    @jax.jit
    def step(params, opt, batch, rng):
        value, grads = jax.value_and_grad(loss)(params, batch, rng)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, value

    predict = jax.jit(lambda p, b: active_units(*apply(p, b, jax.random.key(0), False, capture=True)))
    keep = ("obs", "goal", "distance")
    with make_batches(cfg, "train", True) as train, make_batches(cfg, "test", False) as test:
        tests = [{k: np.asarray(b[k]) for k in keep} for b, _ in zip(test, range(8))]
        first = {k: np.asarray(v) for k, v in next(train).items() if k in keep}
        params = init(jax.random.key(cfg.seed), first)
        opt, rng, losses, t0 = tx.init(params), jax.random.key(1), [], time.perf_counter()
        for i in range(1, a.steps + 1):
            batch = {k: np.asarray(v) for k, v in next(train).items() if k in keep}
            batch["distance"] = batch["distance"].astype(np.float32)
            rng, k = jax.random.split(rng)
            params, opt, value = step(params, opt, batch, k)
            losses.append(float(value))
            if i % 100 == 0 or i == a.steps:
                out = [jax.device_get(predict(params, b)) for b in tests]
                pred = np.concatenate([o[0] for o in out])
                alive = [int(np.any(np.stack([o[1][layer] for o in out]), axis=0).sum()) for layer in range(2)]
                label = np.concatenate([b["distance"] for b in tests]).astype(np.float64)
                print(json.dumps({"path": a.path, "init": scheme, "overrides": a.overrides, "lr": a.lr, "step": i,
                                  "train_mse": round(float(np.mean(losses[-100:])), 3),
                                  "test_mse": round(float(np.mean((pred - label) ** 2)), 3),
                                  "test_spearman": round(float(spearmanr(pred, label).correlation), 3),
                                  "prediction_std": round(float(pred.std()), 3),
                                  "head_units_alive": alive,
                                  "seconds": round(time.perf_counter() - t0)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
