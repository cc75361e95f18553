"""The loss and the compiled train step.

Loss (reference `train_nomad`, section 5 of the spec), with every mean over the *global* batch so the
value does not depend on how many devices or processes share it:
  goal_mask_b ~ Bernoulli(goal_mask_prob); c = encode(obs, goal, goal_mask) in train mode;
  diffusion = sum_b(action_mask_b * mse_b(eps_hat, eps)) / (sum_b action_mask_b + 0.01 B), the noise added
    to normalized_deltas (a goal-shown sample's label and mask are the batch's goal_normalized_deltas and
    goal_action_mask where it has them: `DataConfig.stop_at_goal_labels`; the reference's are the same);
  distance  = sum_b(shown_b * (d_hat_b - d_b)^2) / (sum_b shown_b + 0.01 B), shown = ~goal_mask
  (per-sample masking: the reference's mask multiplies an already-reduced scalar, a no-op we fix;
  `distance_reduction="reference"` selects its formula, mean_b(d_hat_b - d_b)^2 * m / (m + 0.01) with m
  the shown fraction, for the train-step parity check);
  loss = alpha * distance + (1 - alpha) * diffusion.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import optax

from nomad_jax.config import ModelConfig
from nomad_jax.data.preprocess import to_model_input
from nomad_jax.diffusion import DDPM
from nomad_jax.hostmem import release_freed_memory
from nomad_jax.models.nomad import NoMaD
from nomad_jax.training.config import TrainConfig
from nomad_jax.training.mesh import batch_sharding, replicated
from nomad_jax.training.packing import as_tree
from nomad_jax.training.state import TrainState, ema_decay, ema_update, make_optimizer


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """The reference's reduction: mean(v * m) / (mean(m) + 0.01)."""
    m = mask.astype(values.dtype)
    return jnp.sum(values * m) / (jnp.sum(m) + 0.01 * values.shape[0])


@dataclasses.dataclass(frozen=True)
class Objective:
    """The training objective of a run: `objective(params, batch, rng, train, goal_mask)` -> losses.
    Frozen and hashable, so evaluators compile one program per objective."""

    model: ModelConfig
    goal_mask_prob: float = 0.5
    alpha: float = 1e-4
    distance_reduction: str = "per_sample"  # or "reference" (its no-op mask; module docstring)
    compute_dtype: str = "float32"  # the model's activations; parameters are cast to it per call

    @classmethod
    def of(cls, cfg: TrainConfig, mesh=None) -> "Objective":
        """The run's objective as a program over `mesh` computes it: implementation choices and the
        activations' dtype for the mesh's platform, encoder chunks per batch shard (without a mesh: the
        default backend, one shard)."""
        platform = mesh_platform(mesh)
        shards = mesh.size if mesh is not None else 1
        return cls(cfg.model.for_platform(platform, shards), cfg.goal_mask_prob, cfg.alpha, cfg.distance_reduction,
                   compute_dtype(cfg, platform))

    def __call__(self, params, batch: dict, rng: jax.Array, train: bool = True, goal_mask: jax.Array | None = None,
                 noise: jax.Array | None = None, timesteps: jax.Array | None = None) -> dict[str, jax.Array]:
        """batch: obs uint8 (B, T, H, W, 3), goal uint8 (B, H, W, 3), normalized_deltas (B, L, 2),
        action_mask bool (B,), distance int (B,), optionally goal_normalized_deltas (B, L, 2) and
        goal_action_mask (B,), the labels of goal-shown samples. goal_mask (B,), True hides the goal; noise (B, L, 2) and
        timesteps (B,) int of the diffusion loss. Each is drawn from `rng` unless given."""
        model, ddpm, dt = NoMaD(self.model), DDPM.of(self.model), jnp.dtype(self.compute_dtype)
        b = batch["obs"].shape[0]
        k_mask, k_noise, k_t, k_drop = jax.random.split(rng, 4)
        if goal_mask is None:
            goal_mask = jax.random.uniform(k_mask, (b,)) < self.goal_mask_prob
        if dt != jnp.float32:  # the float32 parameters' gradients flow back through the cast
            params = jax.tree.map(lambda p: p.astype(dt) if jnp.issubdtype(p.dtype, jnp.floating) else p, params)
        obs, goal = to_model_input(batch["obs"]).astype(dt), to_model_input(batch["goal"]).astype(dt)
        c = model.apply(params, obs, goal, goal_mask, train, method=NoMaD.encode, rngs={"dropout": k_drop})
        d_hat = model.apply(params, c, method=NoMaD.predict_distance).astype(jnp.float32)
        x0, action_mask = batch["normalized_deltas"], batch["action_mask"]
        x0 = jnp.where(goal_mask[:, None, None], x0, batch.get("goal_normalized_deltas", x0))
        action_mask = jnp.where(goal_mask, action_mask, batch.get("goal_action_mask", action_mask))
        noise = jax.random.normal(k_noise, x0.shape, x0.dtype) if noise is None else noise
        t = jax.random.randint(k_t, (b,), 0, self.model.num_diffusion_iters) if timesteps is None else timesteps
        eps_hat = model.apply(params, ddpm.add_noise(x0, noise, t).astype(dt), t, c,
                              method=NoMaD.predict_noise).astype(jnp.float32)
        per_sample = jnp.mean((eps_hat - noise) ** 2, axis=(1, 2))
        diffusion = masked_mean(per_sample, action_mask)
        dist_sq = (d_hat - batch["distance"].astype(d_hat.dtype)) ** 2
        if self.distance_reduction == "reference":
            shown = jnp.mean((~goal_mask).astype(dist_sq.dtype))
            distance = jnp.mean(dist_sq) * shown / (shown + 0.01)
        else:
            distance = masked_mean(dist_sq, ~goal_mask)
        return {"loss": self.alpha * distance + (1 - self.alpha) * diffusion, "diffusion_loss": diffusion,
                "dist_loss": distance, "diffusion_mse_unmasked": jnp.mean(per_sample), "dist_sq": dist_sq}


def mesh_platform(mesh=None) -> str:
    """The platform ("cpu", "gpu", "tpu") of the devices a program over `mesh` runs on; without a mesh the
    process's default backend. A TPU program compiled on a CPU host is a "tpu" program."""
    return jax.default_backend() if mesh is None else mesh.devices.flat[0].platform


def compute_dtype(cfg: TrainConfig, platform: str | None = None) -> str:
    """The activations' dtype `cfg.compute_dtype` names for `platform` (default: the default backend's);
    "auto" is bfloat16 on the accelerators only."""
    cpu = (platform or mesh_platform()) == "cpu"
    if cfg.compute_dtype == "bfloat16" and cpu:
        warnings.warn(  # shown once per calling line, however many objectives a run builds
            "compute_dtype=bfloat16 on CPU: XLA:CPU runs it no faster than float32, and its LLVM backend can "
            "abort compiling bf16 programs at full optimisation ('LLVM ERROR: Cannot select ... bf16')", stacklevel=2)
    if cfg.compute_dtype != "auto":
        return cfg.compute_dtype
    return "float32" if cpu else "bfloat16"


def _step_keys(state: TrainState) -> tuple[jax.Array, jax.Array]:
    """(the state's next key data, this step's key): the same split wherever a step part needs it."""
    rng, step_rng = jax.random.split(jax.random.wrap_key_data(state.rng))
    return jax.random.key_data(rng), jax.random.fold_in(step_rng, state.step)


def gradients(state: TrainState, batch: dict, objective: Objective, draws: dict | None = None) -> tuple[dict, dict]:
    """(the loss's gradients w.r.t. `state.params`, packed where they are, the step's losses). `draws`
    ({goal_mask, noise, timesteps}) replaces the step's own random draws, for replaying another
    implementation's."""
    _, step_rng = _step_keys(state)

    def loss_fn(params):
        out = objective(as_tree(params), batch, step_rng, **(draws or {}))
        return out["loss"], out

    grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params)
    return grads, {k: v for k, v in metrics.items() if k != "dist_sq"}


def apply_gradients(state: TrainState, grads: dict, lr: jax.Array, tx, ema_power: float = 0.75,
                    ema_max_decay: float = 0.9999) -> tuple[TrainState, jax.Array]:
    """One AdamW + EMA update of `state` by `grads` -> (the next state, the gradients' global norm)."""
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    updates = jax.tree.map(lambda u: -lr * u, updates)
    params = optax.apply_updates(state.params, updates)
    ema = ema_update(state.ema_params, params, ema_decay(state.step, ema_power, ema_max_decay))
    rng, _ = _step_keys(state)
    return TrainState(state.step + 1, params, ema, opt_state, rng), optax.global_norm(grads)


def train_step(state: TrainState, batch: dict, lr: jax.Array, objective: Objective, tx, ema_power: float = 0.75,
               ema_max_decay: float = 0.9999, draws: dict | None = None) -> tuple[TrainState, dict]:
    """One AdamW + EMA step, `gradients` then `apply_gradients` (as one function; the compiled step runs
    them as two programs)."""
    grads, metrics = gradients(state, batch, objective, draws)
    state, grad_norm = apply_gradients(state, grads, lr, tx, ema_power, ema_max_decay)
    return state, {**metrics, "grad_norm": grad_norm}


@dataclasses.dataclass(frozen=True)
class CompiledTrainStep:
    """`(state, global batch, lr) -> (state, metrics)` as two compiled programs, the gradients and then the
    update (state donated). Compiled apart, the compiler's peak host memory is the larger program's, not
    both together (`nomad` at batch 32 on CPU: ~2.25 against ~2.8 GB, docs/performance.md); the losses
    are the one-program step's to the bit, the gradient norm to float32 rounding (its sum's order)."""

    grads: jax.stages.Compiled
    update: jax.stages.Compiled

    def __call__(self, state: TrainState, batch: dict, lr: jax.Array) -> tuple[TrainState, dict]:
        grads, metrics = self.grads(state, batch)
        state, grad_norm = self.update(state, grads, lr)
        return state, {**metrics, "grad_norm": grad_norm}

    def flops(self) -> float | None:
        """XLA's FLOP count of one step (both programs), None where the backend gives none."""
        total = 0.0
        for program in (self.grads, self.update):
            cost = program.cost_analysis()
            cost = (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}
            if cost.get("flops") is None:
                return None
            total += cost["flops"]
        return total

    def temp_bytes(self) -> int | None:
        """XLA's temporary memory of the step: the larger program's (they run one after the other)."""
        mems = [program.memory_analysis() for program in (self.grads, self.update)]
        return None if any(m is None for m in mems) else max(m.temp_size_in_bytes for m in mems)


def compile_program(fn, mesh, *args):
    """`fn` (jitted) lowered and compiled for `args` on `mesh`'s devices; a program for another platform
    than this process's is kept out of JAX's persistent cache (compiled for devices this process does not
    have, it cannot be loaded back from it)."""
    lowered = fn.lower(*args)
    release_freed_memory()  # the tracer's garbage (~90 MB for `nomad`), else resident under the compile's peak
    min_s = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        if mesh_platform(mesh) != jax.default_backend():
            jax.config.update("jax_persistent_cache_min_compile_time_secs", float("inf"))
        compiled = lowered.compile()
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
    release_freed_memory()  # the compiler's freed heap, else resident under the step's buffers
    return compiled


_COMPILED: dict = {}


def train_programs(cfg: TrainConfig, mesh, shardings: TrainState) -> tuple:
    """The step's two programs, `jax.jit`ted with their shardings, not yet lowered: (grads(state, batch) ->
    (gradients, metrics), update(state, gradients, lr) -> (state, metrics), the state donated)."""
    objective, tx, rep = Objective.of(cfg, mesh), make_optimizer(cfg), replicated(mesh)
    grads = jax.jit(lambda st, b: gradients(st, b, objective), in_shardings=(shardings, batch_sharding(mesh)),
                    out_shardings=(shardings.params, rep))
    update = jax.jit(lambda st, g, lr: apply_gradients(st, g, lr, tx, cfg.ema_power, cfg.ema_max_decay),
                     donate_argnums=0, in_shardings=(shardings, shardings.params, rep), out_shardings=(shardings, rep))
    return grads, update


def compile_train_step(cfg: TrainConfig, mesh, shardings: TrainState, state: TrainState,
                       batch: dict) -> CompiledTrainStep:
    """The sharded train step compiled ahead of time for the shapes of `state` and `batch` (so the
    processes of a job can line up after compiling). Training, the benchmark and the distributed check all
    run this. Memoised in the process by what the programs depend on (objective, optimizer, EMA, mesh,
    shardings, shapes): runs that differ in schedule, data, logging or checkpointing reuse them."""
    avals = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), (state, batch))
    leaves, treedef = jax.tree.flatten((shardings, avals))
    objective = Objective.of(cfg, mesh)
    key = (objective, cfg.weight_decay, cfg.clip_norm, cfg.ema_power, cfg.ema_max_decay, mesh, treedef, tuple(leaves))
    if key not in _COMPILED:
        grads, update = train_programs(cfg, mesh, shardings)
        _COMPILED[key] = CompiledTrainStep(compile_program(grads, mesh, state, batch),
                                           compile_program(update, mesh, state, avals[0].params, jnp.float32(0)))
    return _COMPILED[key]
