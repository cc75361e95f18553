"""Model configuration: one frozen dataclass, named presets.

Every architectural number lives here, and so does the contract the model shares with the data pipeline
and the runtime: the frames it sees (`image_size`, `context_size`), the horizon it predicts
(`len_traj_pred`), the action normalisation (`action_stats`) and, in `Normalization`, the units that turn
its outputs into metres. The pipeline and the runtime take these from a `ModelConfig`; they keep no copy.

The `nomad` preset is the reference `nomad.yaml` merged over `defaults.yaml` (see docs/architecture.md);
`tiny` keeps every code path but is small enough that a test compiles and runs it in seconds.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Callable


# -- what a setting may be: one test for values from code, files and overrides, one parser for flags --
@dataclasses.dataclass(frozen=True)
class Kind:
    description: str  # the errors' words: "{field} must be {description}, got {value}"
    test: Callable[[Any], bool]
    parse: Callable[[str], Any]  # a command line's text -> the value (ValueError where it is not one)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise ValueError(text)
    return text == "on"


POSITIVE_INT = Kind("an integer >= 1", lambda v: _is_int(v) and v >= 1, int)
NON_NEGATIVE_INT = Kind("an integer >= 0", lambda v: _is_int(v) and v >= 0, int)
POSITIVE = Kind("a finite number > 0", lambda v: _is_number(v) and v > 0, float)
NON_NEGATIVE = Kind("a finite number >= 0", lambda v: _is_number(v) and v >= 0, float)
SWITCH = Kind("true or false (on|off on a command line)", lambda v: isinstance(v, bool), _on_off)


def setting(default, kind: Kind, help: str, *, metavar: str | None = None, off: bool = False):
    """A config field with its kind (`check_settings`) and its flag's help (`cli.add_setting_flags`).
    `off`: None is a value too, written "off" on a command line."""
    return dataclasses.field(default=default, metadata={"kind": kind, "help": help, "metavar": metavar, "off": off})


def check_settings(obj: Any, prefix: str) -> None:
    """A settings dataclass's one-line error: the first field declared with `setting` whose value is not of
    its kind, named `prefix + field`."""
    for f in dataclasses.fields(obj):
        kind, v = f.metadata.get("kind"), getattr(obj, f.name)
        if kind is not None and not (v is None and f.metadata["off"]) and not kind.test(v):
            raise ValueError(f"{prefix}{f.name} must be {kind.description}, got {v!r}")


def check_positive(obj: Any, prefix: str, numbers: tuple[str, ...] = (), integers: tuple[str, ...] = ()) -> None:
    """`check_settings` for fields named here: the first of `numbers` that is not a finite number > 0,
    then the first of `integers` that is not an integer >= 1."""
    for names, kind in ((numbers, POSITIVE), (integers, POSITIVE_INT)):
        for name in names:
            v = getattr(obj, name)
            if not kind.test(v):
                raise ValueError(f"{prefix}{name} must be {kind.description}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ActionStats:
    """Min-max statistics of the per-step action deltas, in dataset units (metres / waypoint spacing), per
    axis (x forward, y left)."""

    min: tuple[float, float] = (-2.5, -4.0)
    max: tuple[float, float] = (5.0, 4.0)

    def __post_init__(self):
        ok = all(isinstance(v, (tuple, list)) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
            for v in (self.min, self.max))
        if not ok or not all(lo < hi for lo, hi in zip(self.min, self.max)):
            raise ValueError(f"action_stats min={self.min!r} max={self.max!r}: must be two finite numbers each, "
                             "min < max per axis")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """NoMaD architecture.

    Images are `image_size = (height, width)`; the observation holds `context_size + 1` frames, oldest
    first. `width_coefficient` / `depth_coefficient` scale the EfficientNet-B0 backbone exactly as
    EfficientNet does (1.0 / 1.0 is B0).
    """

    context_size: int = 3
    image_size: tuple[int, int] = (96, 96)
    encoding_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    ff_dim_factor: int = 4
    len_traj_pred: int = 8
    action_dim: int = 2
    down_dims: tuple[int, ...] = (64, 128, 256)
    diffusion_step_embed_dim: int = 256
    unet_kernel_size: int = 3
    unet_groups: int = 8
    num_diffusion_iters: int = 10
    width_coefficient: float = 1.0
    depth_coefficient: float = 1.0
    efficientnet_dropout: float = 0.2
    drop_connect_rate: float = 0.2
    transformer_dropout: float = 0.1
    # What c_t is read from the transformer's output tokens: "mean" (the reference), "goal" (the goal
    # token's output when the goal is shown) or "goal_plus_mean" (the observation tokens' mean, plus the
    # goal token's output when the goal is shown); VisionEncoder.
    readout: str = "mean"
    # Factor on the sinusoidal position table added to the tokens (1: the reference).
    position_scale: float = 1.0
    # Slope of the distance head's hidden activations below zero: 0 is the reference's ReLU (every
    # preset); > 0 a leaky ReLU, an experiment lever for a distance head whose units die.
    distance_negative_slope: float = 0.0
    # "shift": depthwise convs as k*k shifted multiply-adds (7x faster on XLA:CPU than a grouped conv);
    # "conv": feature_group_count conv (what accelerators are tuned for); "auto": shift on CPU only.
    depthwise_impl: str = "auto"
    # Every other convolution (the encoders' 1x1 and 3x3, the U-Net's 1D and transposed 1D): "matmul",
    # as one matmul over stacked windows (XLA:CPU runs a conv's weight gradient 4-5x slower than the same
    # matmul), "conv", the native convolution (what accelerators are tuned for), or "auto": matmul on
    # CPU only. Same parameters and result (`test_conv_implementations_agree`).
    conv_impl: str = "auto"
    # Frames per chunk when an EfficientNet runs over many frames: the trunk runs as a scan over chunks,
    # rematerialised in the backward pass, so each chunk's activations stay in cache (2x faster training
    # on XLA:CPU). -1: on CPU for large batches (see efficientnet._chunk_size), off elsewhere; 0: off.
    # Same result (GroupNorm is per frame).
    encoder_chunk: int = -1
    # How many devices split the batch in the program being built (the train step sets it from its mesh):
    # encoder chunks are then cut within each device's own rows, so no device needs another's frames.
    batch_shards: int = 1
    # The image backbone of both encoders: "efficientnet" (the reference's EfficientNet-B0, scaled by the
    # coefficients above) or "convnet" (models.convnet: 3x3 stride-2 convs of `convnet_widths`, GroupNorm,
    # ReLU; the CPU simulator recipe, docs/deviations.md), pooled by `convnet_pool`: "mean" over space or
    # "flatten" (keeps where a feature is in the view).
    backbone: str = "efficientnet"
    convnet_widths: tuple[int, ...] = (32, 64, 128, 128)
    convnet_pool: str = "mean"
    action_stats: ActionStats = ActionStats()
    # Fields that older checkpoints still carry and nothing reads any more.
    REMOVED_FIELDS: typing.ClassVar[frozenset] = frozenset({"max_goal_distance"})

    def __post_init__(self):
        if self.backbone not in ("efficientnet", "convnet"):
            raise ValueError(f"model backbone={self.backbone!r}: must be 'efficientnet' or 'convnet'")
        if self.convnet_pool not in ("mean", "flatten"):
            raise ValueError(f"model convnet_pool={self.convnet_pool!r}: must be 'mean' or 'flatten'")
        for name, allowed in (("depthwise_impl", DEPTHWISE_IMPLS), ("conv_impl", CONV_IMPLS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"model {name}={getattr(self, name)!r}: must be one of {', '.join(allowed)}")
        if self.readout not in READOUTS:
            raise ValueError(f"model readout={self.readout!r}: must be one of {', '.join(READOUTS)}")
        if not (isinstance(self.position_scale, (int, float)) and math.isfinite(self.position_scale)
                and self.position_scale >= 0):
            raise ValueError(f"model position_scale={self.position_scale!r}: must be a finite number >= 0")
        if not (isinstance(self.distance_negative_slope, (int, float)) and 0 <= self.distance_negative_slope < 1):
            raise ValueError(f"model distance_negative_slope={self.distance_negative_slope!r}: must be in [0, 1)")
        check_positive(self, "model ", integers=("batch_shards",))
        if not (len(self.image_size) == 2 and all(isinstance(v, int) and v >= 1 for v in self.image_size)):
            raise ValueError(f"model image_size={self.image_size!r}: must be (height, width), two integers >= 1")
        check_positive(self, "model ", integers=("encoding_size", "num_heads", "ff_dim_factor", "len_traj_pred",
                                                 "action_dim", "diffusion_step_embed_dim", "unet_kernel_size",
                                                 "unet_groups", "num_diffusion_iters"))
        for name in ("context_size", "num_layers"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ValueError(f"model {name}={v!r}: must be an integer >= 0")
        if self.num_layers and self.encoding_size % self.num_heads:
            raise ValueError(f"model num_heads={self.num_heads}: must divide encoding_size={self.encoding_size} "
                             "(each attention head takes encoding_size / num_heads channels)")
        for name in ("down_dims", "convnet_widths"):
            v = getattr(self, name)
            if not (v and all(isinstance(x, int) and x >= 1 for x in v)):
                raise ValueError(f"model {name}={v!r}: must be one or more integers >= 1")
        if any(d % self.unet_groups for d in self.down_dims):
            raise ValueError(f"model down_dims={self.down_dims}: each must be a multiple of unet_groups="
                             f"{self.unet_groups} (the U-Net's GroupNorm)")
        smallest = 32 if self.backbone == "efficientnet" else 2 ** len(self.convnet_widths)
        if min(self.image_size) < smallest:
            raise ValueError(f"model image_size={self.image_size!r}: the {self.backbone} backbone takes at least "
                             f"{smallest} x {smallest} pixels (it downsamples {smallest}x)")

    def for_platform(self, platform: str, batch_shards: int = 1) -> "ModelConfig":
        """This config with its "auto" implementation choices made for the devices a program is compiled
        for ("cpu", "gpu", "tpu"), not for the process's default backend: a TPU program compiled on a CPU
        host gets the native convolutions and no encoder chunking. On CPU the chunking stays the
        batch-size rule of `efficientnet._chunk_size`. Same parameters and result either way."""
        cpu = platform == "cpu"
        forms = {"depthwise_impl": "shift" if cpu else "conv", "conv_impl": "matmul" if cpu else "conv"}
        out = {k: v for k, v in forms.items() if getattr(self, k) == "auto"}
        if self.encoder_chunk < 0 and not cpu:
            out["encoder_chunk"] = 0
        return dataclasses.replace(self, **out, batch_shards=batch_shards)

    @property
    def num_frames(self) -> int:
        return self.context_size + 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "model", strict: bool = False) -> "ModelConfig":
        return from_dict(cls, d, where, strict)


@dataclasses.dataclass(frozen=True)
class Corrections:
    """How DAgger's expert corrections are collected (`sim.dagger`): the policy drives `tasks` tasks of
    `kinds` in training worlds (and `test_tasks` in the dataset's test worlds; None: tasks // 10), at most
    `max_ticks` ticks each; every `fork_every` ticks the expert branches off for `fork_ticks` ticks. The
    one home of these settings: the recipe's `dagger` config extends it, the command's flags read it."""

    tasks: int = setting(60, POSITIVE_INT, "policy drives in training worlds")
    test_tasks: int | None = setting(None, POSITIVE_INT, "drives in the dataset's test worlds (unset or 'off': "
                                     "tasks / 10)", off=True)
    kinds: tuple[str, ...] = ("navigation", "exploration")
    max_ticks: int = setting(160, POSITIVE_INT, "policy ticks per drive at most")
    fork_every: int = setting(4, POSITIVE_INT, "policy ticks between expert branches")
    fork_ticks: int = setting(24, POSITIVE_INT, "expert ticks per branch")

    def __post_init__(self):
        check_settings(self, "dagger.")


READOUTS = ("mean", "goal", "goal_plus_mean")
# How a program computes the model, not what it computes: free to differ between a checkpoint and a run.
IMPLEMENTATION_FIELDS = ("depthwise_impl", "conv_impl", "encoder_chunk", "batch_shards")
DEPTHWISE_IMPLS = ("auto", "shift", "conv")
CONV_IMPLS = ("auto", "matmul", "conv")

# How fresh weights are drawn (`models.nomad.init_variables`): PyTorch's layer defaults or Flax's.
INIT_SCHEMES = ("torch", "flax")


@dataclasses.dataclass(frozen=True)
class Normalization:
    """What turns model outputs into metres; travels with every checkpoint.

    `metric_waypoint_spacing` (m per dataset unit) of the training data; for a converted `nomad.pth`
    the reference deployment's MAX_V / RATE = 0.2 / 4 = 0.05 m. `waypoint_spacing`: frames per predicted
    step. `context_spacing_s`: seconds between context frames during training (0.25 s for 4 Hz data).
    """

    metric_waypoint_spacing: float = 0.05
    waypoint_spacing: int = 1
    context_spacing_s: float = 0.25

    def __post_init__(self):
        check_positive(self, "normalization ", numbers=("metric_waypoint_spacing", "context_spacing_s"),
                       integers=("waypoint_spacing",))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "normalization", strict: bool = False) -> "Normalization":
        return from_dict(cls, d, where, strict)


def conforms(v, hint) -> bool:
    """Whether the JSON value `v` is of the field type `hint` (an int is a float; a list is a tuple)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is bool:
        return isinstance(v, bool)
    if hint is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if hint is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if hint is str:
        return isinstance(v, str)
    if hint is type(None):
        return v is None
    if origin in (typing.Union, types.UnionType):
        return any(conforms(v, a) for a in args)
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(conforms(x, args[0]) for x in v)
        return len(v) == len(args) and all(conforms(x, a) for x, a in zip(v, args))
    return True


def field_value(v, hint):
    """A JSON or override value `v` that `conforms` to `hint`, as the field holds it: lists as tuples, an
    integer of a float field as a float."""
    if hint is float and isinstance(v, int):
        return float(v)
    if isinstance(v, list):
        return tuple(tuple(x) if isinstance(x, list) else x for x in v)
    return v


def type_name(hint) -> str:
    return str(hint) if typing.get_args(hint) else getattr(hint, "__name__", str(hint))


def from_dict(cls, d: dict[str, Any], where: str = "", strict: bool = False):
    """A frozen config dataclass from its `dataclasses.asdict` form (JSON lists back to tuples, nested
    configs rebuilt); unknown fields are refused by name. `strict` (a file of the current format): every
    field must be there and of its type, or it is refused naming the field."""
    where = where or cls.__name__
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected an object, got {type(d).__name__}")
    d = {k: v for k, v in d.items() if k not in getattr(cls, "REMOVED_FIELDS", ())}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown}")
    missing = sorted(f.name for f in dataclasses.fields(cls) if f.name not in d)
    if strict and missing:
        raise ValueError(f"{where}: missing fields {missing}")
    out = {}
    for k, v in d.items():
        hint = hints[k]
        if dataclasses.is_dataclass(hint):
            v = from_dict(hint, v, f"{where}.{k}", strict)
        elif strict and not conforms(v, hint):
            raise ValueError(f"{where}.{k}: expected {type_name(hint)}, got {v!r}")
        elif isinstance(v, list):
            v = field_value(v, hint)
        out[k] = v
    try:
        return cls(**out)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


PRESETS: dict[str, ModelConfig] = {
    # The reference recipe (nomad.yaml): 15,697,915 parameters.
    "nomad": ModelConfig(),
    # Every code path of `nomad`, a few hundred thousand parameters, 32x32 images.
    "tiny": ModelConfig(
        image_size=(32, 32),
        encoding_size=32,
        num_layers=1,
        num_heads=2,
        ff_dim_factor=2,
        down_dims=(16, 32, 64),
        diffusion_step_embed_dim=32,
        width_coefficient=0.5,
        depth_coefficient=0.25,
    ),
}


def get_model_config(name: str, **overrides: Any) -> ModelConfig:
    """Returns the named preset with field overrides applied."""
    if name not in PRESETS:
        raise KeyError(f"unknown model preset {name!r}; choose from {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)
