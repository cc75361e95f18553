"""Training-step parity with the official loop: 20 AdamW + EMA steps of our compiled step, from the
reference's initial weights with its random draws replayed, against golden numbers from
`train_nomad` (tests/golden/make_train_parity.py wrote them with the refbench venv; no torch here).

The reference's behaviour is selected where we deviate on purpose: its distance-loss reduction
(`distance_reduction="reference"`) and its constant learning rate over these 20 steps (the lr is a step
input). Dropout and drop-connect are off on both sides."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "golden" / "train_parity.npz"
LR = 1e-4


def _torch_layout(params: dict) -> dict[str, np.ndarray]:
    """Our parameter tree as {reference state_dict key: flat array in PyTorch layout}."""
    from nomad_jax.convert.rename import iter_leaves, to_torch, torch_key

    return {torch_key(path): to_torch(path[-1], np.ndim(v))(np.asarray(v)).reshape(-1)
            for path, v in iter_leaves(params)}


@pytest.mark.slow
def test_twenty_steps_reproduce_the_reference_training_loop(reference_model):
    from nomad_jax.training.config import TrainConfig
    from nomad_jax.training.packing import Layout
    from nomad_jax.training.state import TrainState, make_optimizer
    from nomad_jax.training.step import Objective, train_step

    z = np.load(GOLDEN)
    config, variables = reference_model
    model = dataclasses.replace(config, efficientnet_dropout=0.0, drop_connect_rate=0.0, transformer_dropout=0.0)
    cfg = TrainConfig(model=model, batch_size=8, alpha=1e-4, distance_reduction="reference", weight_decay=0.01,
                      compute_dtype="float32")  # the reference trains in float32 on any device
    objective, tx = Objective.of(cfg), make_optimizer(cfg)
    batch = {k: jnp.asarray(z[f"input/{k}"]) for k in ("obs", "goal", "normalized_deltas", "distance", "action_mask")}
    params = Layout.of(variables).pack(jax.tree.map(jnp.asarray, variables))  # as the training programs hold it
    state = TrainState(jnp.zeros((), jnp.int32), params, params, tx.init(params),
                       jax.random.key_data(jax.random.key(0)))

    # The suite compiles without LLVM's optimisation (tests/conftest.py), right for programs that run for
    # milliseconds; this one runs the full model 20 times: optimised, it compiles 20 % slower and runs 4x
    # faster (5.1 -> 1.3 s a step on 2 cores), half the test's time. Same float32 results (atol 1e-6).
    @functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 3})
    def step(state, draws):
        return train_step(state, batch, jnp.float32(LR), objective, tx, cfg.ema_power, cfg.ema_max_decay, draws)

    losses = {k: [] for k in ("loss", "dist_loss", "diffusion_loss")}
    for n in range(len(z["loss"])):
        draws = {"goal_mask": z["input/goal_mask"][n], "noise": z["input/noise"][n],
                 "timesteps": z["input/timesteps"][n]}
        state, metrics = step(state, draws)
        for k in losses:
            losses[k].append(float(metrics[k]))
    for k, ours in losses.items():
        np.testing.assert_allclose(ours, z[k], rtol=1e-5, atol=1e-6, err_msg=k)  # float32 at ~120

    final, ema = _torch_layout(state.params.tree()["params"]), _torch_layout(state.ema_params.tree()["params"])
    keys = sorted({k.split("/")[1] for k in z.files if k.startswith("param/")})
    compared = [k for k in keys if k in final]
    assert len(compared) == len(final), sorted(set(final) - set(keys))  # every tensor of ours has a golden
    for k in compared:
        idx = z[f"param/{k}/index"]
        np.testing.assert_allclose(final[k][idx], z[f"param/{k}/final"], rtol=0, atol=1e-4, err_msg=k)
        np.testing.assert_allclose(ema[k][idx], z[f"param/{k}/ema"], rtol=0, atol=1e-4, err_msg=f"{k} (EMA)")
    # The steps moved the weights (a comparison of two unchanged copies would pass too).
    init = _torch_layout(variables["params"])
    moved = [k for k in compared if z[f"param/{k}/delta_norm"] > 0]
    assert len(moved) > 0.9 * len(compared)
    for k in moved:
        delta = float(np.linalg.norm(final[k] - init[k]))
        assert delta == pytest.approx(float(z[f"param/{k}/delta_norm"]), rel=0.05, abs=1e-4), k
