"""Train state, optimiser, learning-rate schedule, EMA, and the sharded state of a run.

The learning rate is an input of the compiled step (computed on the host from `lr_schedule`), not a
constant inside it: runs that differ only in `steps`, `warmup_steps` or `lr` share one compiled program.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nomad_jax.config import IMPLEMENTATION_FIELDS
from nomad_jax.training.config import TrainConfig, upgraded
from nomad_jax.training.mesh import FSDP, packed_sharding, param_sharding, replicated
from nomad_jax.training.packing import Layout, is_packed, pack_state, unpack_state


@flax.struct.dataclass
class TrainState:
    """A run's state. The step's programs hold `params`, `ema_params` and the optimizer's moments packed
    (`training.packing`); checkpoints hold them as trees (`saved_form`)."""

    step: jax.Array  # int32 scalar: optimizer updates done
    params: Any
    ema_params: Any
    opt_state: Any
    rng: jax.Array  # uint32 key data (a raw array, so orbax stores it like any other leaf)


def lr_schedule(cfg: TrainConfig):
    """step (0-based) -> the learning rate of that optimizer update, k = step + 1 of `steps`: a linear
    warmup to `lr` over the first `cfg.warmup` updates (lr * k / warmup), then a cosine decay from `lr`
    that would reach 0 one update after the last. No update runs at a rate of 0, the first and the last
    included.

    (The reference steps a per-epoch schedule twice per epoch: one full cosine down-and-up in 100
    epochs. We run the schedule it intended; docs/training.md.)
    """
    warmup, total, peak = cfg.warmup, cfg.steps, cfg.lr

    def rate(step):
        k = step + 1
        if k <= warmup:
            return peak * k / warmup
        return peak * 0.5 * (1.0 + math.cos(math.pi * min((k - warmup - 1) / max(total - warmup, 1), 1.0)))

    return rate


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """AdamW (torch defaults: b1 0.9, b2 0.999, eps 1e-8) with weight decay on every parameter, before the
    learning rate: the step applies `-lr * update` with the lr it is given (optax.adamw, lr factored out)."""
    tx = optax.chain(optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8), optax.add_decayed_weights(cfg.weight_decay))
    if cfg.clip_norm:
        tx = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), tx)
    return tx


def ema_decay(n: jax.Array, power: float = 0.75, max_decay: float = 0.9999) -> jax.Array:
    """diffusers 0.11.1 EMAModel: 0 for the first two updates, then min(max, 1 - n^-power)."""
    n = n.astype(jnp.float32)
    return jnp.where(n <= 1, 0.0, jnp.minimum(max_decay, 1.0 - jnp.maximum(n, 1.0) ** -power))


def ema_update(ema, params, decay):
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)


def initial_params(cfg: TrainConfig) -> dict:
    """Fresh weights (seed `cfg.seed`), or those of `cfg.init_from` when they fit the run's model."""
    from nomad_jax.models.nomad import init_variables

    if not cfg.init_from:
        variables = init_variables(cfg.model, cfg.seed, cfg.init_scheme)
        if cfg.distance_bias_init:
            head = variables["params"]["dist_pred_net"]["network_4"]
            head["bias"] = np.full_like(head["bias"], cfg.data.max_goal_distance / 2)
        return variables
    from nomad_jax.artifacts import load_model

    model_cfg, variables, _ = load_model(cfg.init_from)
    check_same_model(model_cfg, cfg.model, f"--init-from {cfg.init_from}")
    return variables


def check_same_model(theirs, ours, what: str) -> None:
    """Refuses a model config that differs from the run's, naming every differing field and both values
    (the CPU/accelerator implementation choices excepted)."""
    diff = [f"model.{f.name} is {getattr(theirs, f.name)!r} there but {getattr(ours, f.name)!r} in this run"
            for f in dataclasses.fields(ours)
            if f.name not in IMPLEMENTATION_FIELDS and getattr(theirs, f.name) != getattr(ours, f.name)]
    if diff:
        raise ValueError(f"{what}: " + "; ".join(diff) + " (override those keys or pick a matching preset)")


# Fields whose change on a resume would change what the labels, and so the model, mean (units, the
# normalisation's source, which goals are labelled as what): refused. Every other difference (lr,
# batch size, steps, evaluation) is said and taken.
MEANING_FIELDS = ("data.waypoint_spacing", "data.stop_at_goal_labels", "data.max_goal_distance",
                  "data.action_distance_range", "action_stats_from", "goal_mask_prob", "alpha",
                  "distance_reduction")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k != "model":
            out.update(_flat(v, f"{prefix}{k}."))
        elif k != "model":
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def resume_changes(saved: dict, cfg: TrainConfig, what: str) -> list[str]:
    """The run's saved TrainConfig (a dict, as its checkpoints record it) against this one, the model
    aside (`check_same_model`): refuses, naming them, differences in `MEANING_FIELDS`; returns the
    others as "key: old -> new"."""
    old, new = _flat(upgraded(saved)), _flat(json.loads(json.dumps(cfg.to_dict(), default=list)))
    diff = {k: (old.get(k), new.get(k)) for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)}
    meaning = [f"{k} is {a!r} there but {b!r} in this run" for k, (a, b) in diff.items() if k in MEANING_FIELDS]
    if meaning:
        raise ValueError(f"{what}: " + "; ".join(meaning) + " (they change what the labels mean; start a new run, "
                         "or fine-tune from this one with --init-from)")
    return [f"{k}: {a!r} -> {b!r}" for k, (a, b) in diff.items()]


def _init_fn(cfg: TrainConfig):
    """params -> the run's first TrainState (the `make_optimizer(cfg)` state, EMA = params)."""
    tx, key = make_optimizer(cfg), jax.random.key_data(jax.random.key(cfg.seed))

    def init(p):
        return TrainState(jnp.zeros((), jnp.int32), p, jax.tree.map(jnp.copy, p), tx.init(p), key)

    return init


def param_layout(mesh, params, min_size: int) -> Layout:
    """The packed layout of `params` on `mesh`: the leaves `mesh.param_sharding` would shard (with fsdp) in
    the buffers split over the fsdp axis, the rest replicated."""
    return Layout.of(params, lambda x: not param_sharding(mesh, x, min_size).is_fully_replicated, mesh.shape[FSDP])


def create_state(cfg: TrainConfig, mesh) -> tuple[TrainState, TrainState]:
    """(state, its shardings), packed: parameters drawn on the host, packed there and placed shard by
    shard; the rest (the `make_optimizer(cfg)` state) created sharded by jit(init) from its `eval_shape`."""
    host = initial_params(cfg)
    layout = param_layout(mesh, host, cfg.fsdp_min_size)
    packed = layout.pack(jax.tree.map(np.asarray, host))
    params = jax.tree.map(lambda x, s: jax.make_array_from_callback(x.shape, s, lambda i: x[i]), packed,
                          packed_sharding(mesh, layout))
    init = _init_fn(cfg)
    shardings = state_shardings(jax.eval_shape(init, params), mesh, cfg.fsdp_min_size)
    return jax.jit(init, out_shardings=shardings)(params), shardings


def abstract_train_state(cfg: TrainConfig, mesh) -> tuple[TrainState, TrainState]:
    """(the run's packed state as ShapeDtypeStructs on its shardings, the shardings), with nothing allocated
    or read: what the step is compiled for on devices this process does not have (`training.compile_check`)."""
    from nomad_jax.models.nomad import param_shapes

    shapes = param_shapes(cfg.model)
    layout = param_layout(mesh, shapes, cfg.fsdp_min_size)
    abstract = jax.eval_shape(_init_fn(cfg), jax.eval_shape(layout.pack, shapes))
    shardings = state_shardings(abstract, mesh, cfg.fsdp_min_size)
    return abstract_state(abstract, shardings), shardings


def state_shardings(abstract: TrainState, mesh, min_size: int) -> TrainState:
    """The shardings of a state, packed (by its layout's groups) or as trees (`mesh.param_sharding`)."""
    def of(x):
        if is_packed(x):
            return packed_sharding(mesh, x.layout)
        return param_sharding(mesh, x, min_size) if x.ndim else replicated(mesh)

    return jax.tree.map(of, abstract, is_leaf=is_packed).replace(step=replicated(mesh), rng=replicated(mesh))


def abstract_state(like: TrainState, shardings: TrainState) -> TrainState:
    """ShapeDtypeStructs of `like` on `shardings`: what a checkpoint restores onto, whatever saved it."""
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), like, shardings)


def saved_form(state: TrainState, mesh, min_size: int) -> TrainState:
    """What a checkpoint of the packed `state` holds, as ShapeDtypeStructs on their shardings: every packed
    tree unpacked."""
    tree = jax.eval_shape(unpack_state, state)
    return abstract_state(tree, state_shardings(tree, mesh, min_size))


@jax.jit
def unpacked(state: TrainState) -> TrainState:
    """The packed `state` as checkpoints and evaluators take it (copies: the step donates its buffers)."""
    return unpack_state(state)


def packed(tree_state: TrainState, like: TrainState, shardings: TrainState) -> TrainState:
    """A state of trees (a restored checkpoint) packed as `like` (the run's packed state), on `shardings`."""
    layout = like.params.layout
    return jax.jit(lambda t: pack_state(t, layout), out_shardings=shardings)(tree_state)
