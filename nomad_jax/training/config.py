"""Training configuration: a frozen dataclass with named presets (`nomad`, `demo`, `tiny`)."""

from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from typing import Any

from nomad_jax.config import (
    INIT_SCHEMES,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    SWITCH,
    ActionStats,
    Corrections,
    ModelConfig,
    check_settings,
    conforms,
    field_value,
    from_dict,
    get_model_config,
    setting,
    type_name,
)
from nomad_jax.data.pipeline import DataConfig
from nomad_jax.deployment import DEPLOYMENTS, DeploymentConfig

COMPUTE_DTYPES = ("auto", "float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class DaggerConfig(Corrections):
    """Rounds of corrections after the schedule (`nomad_jax.recipe`; docs/deviations.md, "dagger-rounds").
    Each round lets the latest policy collect corrections (`Corrections`: tasks with expert branches in
    training worlds, `sim.dagger`), then fine-tunes it from its EMA weights for `steps` steps at `lr` on
    the run's own data (weight `expert_weight`, split evenly) and every round's branches so far (the
    rest, split evenly). 0 rounds: the schedule alone."""

    rounds: int = setting(0, NON_NEGATIVE_INT, "rounds of corrections after the schedule")
    steps: int = setting(2000, POSITIVE_INT, "fine-tune steps per round")
    lr: float = setting(1e-4, POSITIVE, "the rounds' learning rate")
    warmup_steps: int = 50
    expert_weight: float = 0.5

    def __post_init__(self):
        super().__post_init__()  # every field declared with `setting`, these rounds' included
        if not 0 < self.expert_weight < 1:
            raise ValueError(f"dagger.expert_weight must be in (0, 1), got {self.expert_weight!r}")


@dataclasses.dataclass(frozen=True)
class OfflineEval:
    """Test-split metrics with the reference's names on the EMA weights (`training.evals`; logged
    suffixed " (test)"), every `every` steps and at the last one (0: never, e.g. a run evaluated afterwards
    by `python -m nomad_jax.eval`)."""

    every: int = setting(1000, NON_NEGATIVE_INT, "steps between evaluations (0: never)")
    batches: int = setting(4, POSITIVE_INT, "test batches per evaluation")
    sampling: bool = setting(True, SWITCH, "also the sampled-trajectory metrics (uc_/gc_*), as the reference "
                             "logs; single-process runs only")

    def __post_init__(self):
        check_settings(self, "test_eval.")


@dataclasses.dataclass(frozen=True)
class ClosedLoopEval:
    """Simulator benchmarks on the EMA weights during training (`training.evals`, `evaluation.closed_loop`):
    `episodes` episodes of each of `benchmarks`, in block `worlds` of unseen worlds (not the benchmark's
    block 0 or the second held-out block 1; docs/simulator.md), every `every` steps (0: never) and at the
    last one. Single-process runs only."""

    every: int = setting(0, NON_NEGATIVE_INT, "steps between runs (0: never)")
    benchmarks: tuple[str, ...] = ("navigation", "exploration")
    episodes: int = setting(4, POSITIVE_INT, "episodes per benchmark")
    worlds: int = setting(9, NON_NEGATIVE_INT, "the block of unseen worlds the episodes are drawn from")

    def __post_init__(self):
        check_settings(self, "sim_eval.")


# Fields of earlier configs (a run's config.json, checkpoint meta, command lines), and where they live now.
RENAMED = {"eval_every": "test_eval.every", "eval_batches": "test_eval.batches", "eval_sampling": "test_eval.sampling",
           "sim_eval_every": "sim_eval.every", "sim_eval_benchmarks": "sim_eval.benchmarks",
           "sim_eval_episodes": "sim_eval.episodes", "sim_eval_worlds": "sim_eval.worlds"}


def upgraded(d: dict[str, Any]) -> dict[str, Any]:
    """A TrainConfig's dict as an earlier version wrote it, in today's fields (`RENAMED`)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items() if k not in RENAMED}
    for old, new in RENAMED.items():
        if old in d:
            head, tail = new.split(".")
            out.setdefault(head, {})
            if isinstance(out[head], dict):
                out[head].setdefault(tail, d[old])
    return out


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig = get_model_config("nomad")
    data: DataConfig = DataConfig()
    batch_size: int = 256  # global, over all processes and devices
    steps: int = 100_000
    lr: float = 1e-4
    warmup_steps: int = 1000
    # The warmup as a fraction of `steps` instead (None: `warmup_steps`), so it scales with the run.
    warmup_fraction: float | None = None
    weight_decay: float = 0.01
    clip_norm: float | None = None  # global-norm clipping; the reference clips nothing
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    goal_mask_prob: float = 0.5
    alpha: float = 1e-4  # loss = alpha * distance + (1 - alpha) * diffusion
    # "per_sample": the distance loss over goal-shown samples only; "reference": the reference's formula,
    # whose mask is a no-op (docs/deviations.md, "per-sample-distance-mask"), to reproduce its training.
    distance_reduction: str = "per_sample"
    # Start the distance head's output bias at the mean label (data.max_goal_distance / 2) instead of
    # PyTorch's U(+-1/4): with a weighted-up distance loss, the first steps' error of ~10 frames otherwise
    # drives every image to one encoding (docs/deviations.md, "distance-bias-init"). Fresh weights only.
    distance_bias_init: bool = False
    # Fresh weights: "torch", PyTorch's layer defaults as the reference trains from; "flax", Flax's
    # (LeCun-normal kernels, zero biases), under which the distance head learns from scratch instead of
    # settling on a constant (docs/deviations.md, "flax-init"). Ignored with `init_from`.
    init_scheme: str = "torch"
    # The activations' dtype in the train step and the evaluators' objective: "float32", "bfloat16"
    # (parameters, gradients and the optimizer stay float32; the losses are reduced in float32), or
    # "auto": bfloat16 on GPU/TPU, float32 on CPU, where XLA runs bf16 matmuls no faster (docs/performance.md).
    compute_dtype: str = "auto"
    fsdp: int = 1  # devices per parameter shard (1: replicate parameters)
    # With fsdp > 1, leaves of fewer elements stay replicated: all-gathering them costs more than storing them.
    fsdp_min_size: int = 2**16
    seed: int = 0
    log_every: int = 50
    test_eval: OfflineEval = OfflineEval()
    sim_eval: ClosedLoopEval = ClosedLoopEval()
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    init_from: str | None = None  # a model directory (e.g. converted from nomad.pth): fine-tune from it
    # A dataset (registry name or directory) whose action statistics the model takes (`data.stats`,
    # computed from its poses on first use and cached beside it), instead of `model.action_stats`.
    action_stats_from: str | None = None
    dagger: DaggerConfig = DaggerConfig()  # rounds of corrections after the schedule (0: none)
    # How the trained policy is driven (recorded in its checkpoints and exports; nomad_jax.deployment)
    deployment: DeploymentConfig = DEPLOYMENTS["reference"]

    def __post_init__(self):
        positive = ("batch_size", "steps", "log_every", "checkpoint_every", "keep_checkpoints", "fsdp", "fsdp_min_size")
        bad = [f"{k}={getattr(self, k)!r} (must be an integer >= 1)" for k in positive
               if not (isinstance(getattr(self, k), int) and getattr(self, k) >= 1)]
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            bad.append(f"lr={self.lr!r} (must be a finite number > 0)")
        if not 0 <= self.goal_mask_prob <= 1:
            bad.append(f"goal_mask_prob={self.goal_mask_prob!r} (must be in [0, 1])")
        if not 0 <= self.alpha <= 1:
            bad.append(f"alpha={self.alpha!r} (must be in [0, 1])")
        if self.warmup_fraction is not None and not 0 <= self.warmup_fraction < 1:
            bad.append(f"warmup_fraction={self.warmup_fraction!r} (must be in [0, 1))")
        if self.warmup_steps < 0 or self.seed < 0:
            bad.append(f"warmup_steps={self.warmup_steps}, seed={self.seed} (must be >= 0)")
        if self.distance_reduction not in ("per_sample", "reference"):
            bad.append(f"distance_reduction={self.distance_reduction!r} (must be 'per_sample' or 'reference')")
        if self.init_scheme not in INIT_SCHEMES:
            bad.append(f"init_scheme={self.init_scheme!r} (must be one of {', '.join(INIT_SCHEMES)})")
        if self.compute_dtype not in COMPUTE_DTYPES:
            bad.append(f"compute_dtype={self.compute_dtype!r} (must be one of {', '.join(COMPUTE_DTYPES)})")
        if not self.data.datasets:
            bad.append("data.datasets is empty")
        if bad:
            raise ValueError("invalid training config: " + "; ".join(bad))

    @property
    def warmup(self) -> int:
        """Warmup updates of the schedule: `warmup_fraction` of the steps, else `warmup_steps`."""
        return self.warmup_steps if self.warmup_fraction is None else int(self.warmup_fraction * self.steps)

    def check_schedule(self) -> None:
        """Refuses a schedule whose warmup is not below its steps: its rate would never reach `lr` (a
        short fine-tune of a preset with a long warmup trains at nearly 0 otherwise)."""
        if self.warmup >= self.steps:
            raise ValueError(f"warmup_steps={self.warmup} is not below steps={self.steps}: the learning rate would "
                             f"never reach lr={self.lr:g} (at most {self.lr * self.steps / self.warmup:.2g}); pass "
                             "warmup_steps=N below the steps, or use --config finetune (docs/training.md)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """What `to_dict` wrote (a run's config.json or checkpoint meta), of this version or an earlier one."""
        return from_dict(cls, upgraded(d))


def _small_model(**kw) -> ModelConfig:
    small = dict(image_size=(64, 64), encoding_size=128, num_layers=2, num_heads=4, down_dims=(32, 64, 128),
                 diffusion_step_embed_dim=64, width_coefficient=0.5, depth_coefficient=0.5)
    return get_model_config("nomad", **{**small, **kw})


# The closed-loop recipe (docs/results.md), shared by `sim` and `sim_large`: deviations from the
# reference model ("goal-token-readout", "position-scale", "sim-action-stats") and from its training
# ("sim-distance-weight", "distance-bias-init", "flax-init"), all in docs/deviations.md. On a CPU budget
# `sim` and the README's `demo` also drop the transformer layers and the position table, so c_t is the
# goal-fusion token itself when the goal is shown, and replace both EfficientNets with the plain ConvNet
# backbone ("convnet-encoders": 3x the samples per second), flattened rather than mean-pooled so the
# features keep where things are in the view ("flattened-features").
#
# Action statistics of the data the simulator recipes train on, `python -m nomad_jax.data.stats minisim_arcs`
# (its 0.5 and 99.5 percentiles, forward -0.29 ... 1.37 and lateral -1.02 ... 1.01 dataset units, widened
# and rounded out): the reference's min-max (-2.5, -4) ... (5, 4), set for the GNM datasets, would leave
# these deltas a normalised std of ~0.08 and the denoiser a lateral signal it hardly sees; these give ~0.3
# ("sim-action-stats").
SIM_ACTION_STATS = ActionStats(min=(-0.5, -1.25), max=(1.55, 1.25))
_SIM_MODEL = dict(readout="goal", position_scale=0.1, action_stats=SIM_ACTION_STATS)
_SIM_CPU_MODEL = {**_SIM_MODEL, "position_scale": 0.0, "num_layers": 0, "backbone": "convnet",
                  "convnet_pool": "flatten"}
_SIM_TRAIN = dict(lr=3e-4, alpha=0.1, distance_bias_init=True, init_scheme="flax", deployment=DEPLOYMENTS["sim"])
# The full recipe's distance-loss weight: at 0.1 its gradient is ~95 % of what reaches the encoders and
# the goal-conditioned path lags; 1e-3 puts it ahead of the undirected one. The 300-step `demo` keeps 0.1.
_SIM_ALPHA = 1e-3
# 1000 generated episodes driven by an expert that arcs round corners instead of turning in place.
_SIM_ARCS_DATA = DataConfig(datasets=("minisim_arcs",), shuffle_buffer=20000)

REQUIRED = "<--data DATASET>"  # a preset field the command line must give
PRESET_FLAGS = {"finetune": ("--init-from", "--data")}  # what a preset cannot run without

PRESETS: dict[str, TrainConfig] = {
    # The reference recipe at batch 256 (per-step warmup + cosine; see docs/training.md).
    "nomad": TrainConfig(data=DataConfig(datasets=("recon", "go_stanford", "cory_hall", "tartan_drive", "sacson"))),
    # Fine-tuning released or trained weights on your robot's data (docs/data.md): `--init-from` the weights
    # and `--data` the dataset are required. A tenth of the reference's rate keeps the pretrained features;
    # the warmup is 5 % of whatever the steps are, so a short run trains at its rate too. The model (and
    # with it the action statistics) is the initial weights'; the labels are in the new data's units
    # (metres per unit measured from its poses), which the checkpoint records.
    "finetune": TrainConfig(data=DataConfig(datasets=(REQUIRED,)), batch_size=64, steps=2000, lr=1e-5,
                            warmup_fraction=0.05, log_every=25, test_eval=OfflineEval(every=500), checkpoint_every=500),
    # The README's main job: the `sim` recipe's model and training on the bundled simulator data, for a few
    # minutes on a laptop CPU.
    "demo": TrainConfig(model=_small_model(**_SIM_CPU_MODEL), data=DataConfig(datasets=("minisim",)),
                        batch_size=32, steps=300, warmup_steps=30, log_every=10, test_eval=OfflineEval(every=150, batches=4),
                        **_SIM_TRAIN, checkpoint_every=100),
    # The closed-loop recipe (docs/results.md): the small model with flattened ConvNet encoders, trained
    # from scratch on `minisim_arcs` (made on first use, ~17 min on 2 cores), c_t the context mean plus the
    # goal token, offline evaluation on 512 test samples every 500 steps; then one DAgger round
    # (`nomad_jax.recipe`; deviation "dagger-rounds"). About 55 min on 2 quiet CPU cores. `sim_eval.every=1000`
    # adds a short closed-loop benchmark on held-out worlds every 1000 steps (~2 min each).
    "sim": TrainConfig(model=_small_model(**{**_SIM_CPU_MODEL, "readout": "goal_plus_mean"}), data=_SIM_ARCS_DATA,
                       batch_size=32, steps=5000, warmup_steps=100, log_every=25, test_eval=OfflineEval(every=500, batches=16),
                       **{**_SIM_TRAIN, "alpha": _SIM_ALPHA}, checkpoint_every=500, dagger=DaggerConfig(rounds=1)),
    # The same recipe at accelerator scale (launch/sim_gpu.sh): the reference-size model at 96 px, batch 256,
    # on the CPU recipe's data (the arcing expert), then two DAgger rounds (on the CPU recipe the second
    # round still raised the closed loop, a third did not).
    "sim_large": TrainConfig(model=get_model_config("nomad", **_SIM_MODEL), data=_SIM_ARCS_DATA, batch_size=256,
                             steps=20000, warmup_steps=500, log_every=50, test_eval=OfflineEval(every=1000, batches=8),
                             **{**_SIM_TRAIN, "alpha": _SIM_ALPHA}, checkpoint_every=1000,
                             sim_eval=ClosedLoopEval(every=2000, episodes=8), dagger=DaggerConfig(rounds=2)),
    # Seconds: the tests' configuration. The `tiny` model with the CPU recipes' flattened ConvNet encoders
    # (half the compile time of the tiny EfficientNets, whose inference, export and gradients are tested
    # on the `tiny` model itself).
    "tiny": TrainConfig(model=get_model_config("tiny", backbone="convnet", convnet_widths=(8, 16),
                                               convnet_pool="flatten"),
                        data=DataConfig(datasets=("minisim",), shuffle_buffer=64, negative_buffer=32),
                        batch_size=8, steps=6, lr=1e-3, warmup_steps=2, log_every=1,
                        test_eval=OfflineEval(every=3, batches=1, sampling=False), checkpoint_every=2,
                        deployment=DEPLOYMENTS["sim"]),
}


def get_train_config(name: str, **overrides: Any) -> TrainConfig:
    if name not in PRESETS:
        near = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"--config {name!r} is not a preset{hint}; choose from {', '.join(sorted(PRESETS))}")
    return apply_overrides(PRESETS[name], overrides)


def apply_overrides(cfg, overrides: dict[str, Any], prefix: str = ""):
    """Dotted overrides: {'lr': 3e-4, 'data.shuffle_buffer': 100, 'model.num_layers': 2}. An unknown key
    or a value of the wrong type is refused naming the key (and the nearest known one)."""
    fields, hints = [f.name for f in dataclasses.fields(cfg)], typing.get_type_hints(type(cfg))
    nested: dict[str, dict[str, Any]] = {}
    flat = {}
    if isinstance(cfg, TrainConfig):
        overrides = {RENAMED.get(k, k): v for k, v in overrides.items()}
    for k, v in overrides.items():
        head, _, tail = k.partition(".")
        sub = getattr(cfg, head, None)
        if head not in fields or (tail and not dataclasses.is_dataclass(sub)):
            known = fields + [f"{f}.{g.name}" for f in fields if dataclasses.is_dataclass(getattr(cfg, f))
                              for g in dataclasses.fields(getattr(cfg, f))]
            near = difflib.get_close_matches(k, known, n=1)
            raise ValueError(f"unknown override key {prefix + k!r}" + (f" (did you mean {prefix + near[0]!r}?)"
                                                                        if near else ""))
        if tail:
            nested.setdefault(head, {})[tail] = v
        elif conforms(v, hints[head]) or (isinstance(v, (list, tuple)) and typing.get_origin(hints[head]) is tuple):
            # a tuple of another length is the config's to refuse, in its own words
            flat[head] = field_value(v, hints[head])
        else:
            raise ValueError(f"override {prefix + k}={v!r}: expected {type_name(hints[head])} like {sub!r}")
    for head, sub in nested.items():
        flat[head] = apply_overrides(flat.get(head, getattr(cfg, head)), sub, f"{prefix}{head}.")
    return dataclasses.replace(cfg, **flat)
