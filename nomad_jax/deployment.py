"""How a checkpoint is driven: the robot's limits and rate, and the navigator's, explorer's and sampler's
settings, as one frozen config recorded with the model.

`DEPLOYMENTS["reference"]` is the official `navigate.py` / `explore.py` on the LoCoBot (robot.yaml);
`DEPLOYMENTS["sim"]` is what the simulator's closed-loop benchmarks are scored with. A training recipe
names its deployment (`TrainConfig.deployment`); the run's checkpoints, `model.json` and `export.json`
carry it, and `Policy.from_checkpoint` reads it back, so the settings a checkpoint was scored with are
the settings a robot drives it with. Every field can be overridden on a command line
(`add_flags` / `overrides`).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from nomad_jax.cli import non_negative_float, non_negative_int, positive_float, positive_int
from nomad_jax.config import check_positive, from_dict


@dataclasses.dataclass(frozen=True)
class RobotProfile:
    """Limits and rate of a robot. The default is the reference deployment's LoCoBot (robot.yaml)."""

    max_v: float = 0.2  # m/s
    max_w: float = 0.4  # rad/s
    rate: float = 4.0  # policy ticks per second (the reference's DT = 1 / rate)

    def __post_init__(self):
        check_positive(self, "RobotProfile.", numbers=("max_v", "max_w", "rate"))

    @property
    def dt(self) -> float:
        """Seconds per tick."""
        return 1.0 / self.rate


# `sim`: the simulator's differential-drive base (`sim.world.World` steps it at this rate).
PROFILES = {"locobot": RobotProfile(), "sim": RobotProfile(max_v=0.4, max_w=1.2, rate=4.0)}


@dataclasses.dataclass(frozen=True)
class DeploymentConfig:
    """The settings of one deployment (docs/runtime.md, "Deployment settings")."""

    radius: int = 4  # localisation window: map nodes either side of the last localised one
    subgoal_ahead: int = 1  # nodes past the localised one to head for
    close_threshold: float | None = 3.0  # predicted steps within which a node counts as reached; None: always
    detect_threshold: float = 4.0  # exploration: predicted steps to the goal image under which to head for it
    goal_hold: int = 0  # exploration: ticks to keep heading for the goal after a detection
    revisit: int = 0  # exploration: older graph nodes compared each tick, in turn, so loops close
    stop_at_goal: bool = True  # navigation: zero velocity while localised at the goal node
    recovery: bool = False  # turn in place when driving on does not move the base (needs odometry)
    orient: bool = False  # navigation: one turn in place first, then face the heading that sees the route
    guidance: float = 1.0  # classifier-free guidance of goal-conditioned samples (1: none)
    resample_noise: bool = True  # fresh diffusion noise every tick (False: one draw per episode)
    profile: RobotProfile = RobotProfile()

    def __post_init__(self):
        check_positive(self, "deployment.", integers=("radius", "subgoal_ahead"),
                       numbers=("detect_threshold",) + (("close_threshold",) if self.close_threshold is not None else ()))
        for name in ("goal_hold", "revisit"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise ValueError(f"deployment.{name} must be an integer >= 0, got {v!r}")
        if not 1 <= self.subgoal_ahead <= self.radius + 1:
            raise ValueError(f"deployment.subgoal_ahead must be in 1 ... radius + 1 = {self.radius + 1} (the "
                             f"localisation window's last node), got {self.subgoal_ahead}")
        if not (isinstance(self.guidance, (int, float)) and 0 <= self.guidance < float("inf")):
            raise ValueError(f"deployment.guidance must be a finite number >= 0 (1: none), got {self.guidance!r}")
        for name in ("stop_at_goal", "recovery", "orient", "resample_noise"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"deployment.{name} must be true or false, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "deployment", strict: bool = False) -> "DeploymentConfig":
        return from_dict(cls, d, where, strict)


DEPLOYMENTS: dict[str, DeploymentConfig] = {
    # navigate.py (radius 4, close threshold 3, the next node, stop at the goal) and explore.py on the LoCoBot
    "reference": DeploymentConfig(),
    # The benchmarks' robot: the simulator base, and two map nodes past the localised one every tick (with
    # a node a second, the next node's view is nearly the robot's own; docs/deviations.md, "Subgoal two
    # nodes ahead" and "Heading past the closest node every tick"); it drives on at the goal, as the
    # simulator scores arrival by position.
    "sim": DeploymentConfig(subgoal_ahead=2, close_threshold=None, stop_at_goal=False, profile=PROFILES["sim"]),
}


def get_deployment(name: str) -> DeploymentConfig:
    if name not in DEPLOYMENTS:
        raise ValueError(f"--deployment {name!r} is not a deployment; choose from {', '.join(sorted(DEPLOYMENTS))}")
    return DEPLOYMENTS[name]


# -- command lines --------------------------------------------------------------------------------------
def _on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def _threshold(text: str) -> float | str:
    return "off" if text == "off" else positive_float(text)  # "off" (None) stays apart from unset


def add_flags(ap: argparse.ArgumentParser) -> None:
    """The flags that override single fields of a checkpoint's recorded deployment (unset: recorded)."""
    g = ap.add_argument_group("deployment (defaults: the checkpoint's recorded settings; docs/runtime.md)")
    g.add_argument("--deployment", choices=sorted(DEPLOYMENTS), help="start from this preset instead")
    g.add_argument("--profile", choices=sorted(PROFILES), help="robot limits and rate")
    g.add_argument("--max-v", type=positive_float, metavar="M/S", help="the robot's top speed (over --profile)")
    g.add_argument("--max-w", type=positive_float, metavar="RAD/S", help="the robot's top turn rate (over --profile)")
    g.add_argument("--rate", type=positive_float, metavar="HZ", help="policy ticks per second (over --profile)")
    g.add_argument("--radius", type=positive_int, help="localisation window: nodes either side of the last")
    g.add_argument("--close-threshold", type=_threshold, help="predicted steps within which the closest node "
                   "counts as reached and the robot heads past it ('off': always past it)")
    g.add_argument("--subgoal-ahead", type=positive_int, help="nodes past the reached one to head for")
    g.add_argument("--detect-threshold", type=positive_float,
                   help="exploration: predicted steps to the goal image under which the robot heads for it")
    g.add_argument("--goal-hold", type=non_negative_int, metavar="TICKS",
                   help="exploration: ticks the robot keeps heading for the goal after a detection")
    g.add_argument("--revisit", type=non_negative_int, metavar="NODES",
                   help="exploration: older graph nodes outside the neighbourhood compared each tick, in turn")
    g.add_argument("--stop-at-goal", type=_on_off, metavar="on|off",
                   help="navigation: zero velocity while localised at the goal node")
    g.add_argument("--recovery", type=_on_off, metavar="on|off",
                   help="turn in place when driving on does not move the base (runtime.recovery)")
    g.add_argument("--orient", type=_on_off, metavar="on|off",
                   help="navigation: turn once in place first, then face the heading that sees the route")
    g.add_argument("--guidance", type=non_negative_float, metavar="W",
                   help="classifier-free guidance of goal-conditioned samples (1: none)")
    g.add_argument("--resample-noise", type=_on_off, metavar="on|off",
                   help="fresh diffusion noise every tick (off: one draw per episode)")


FIELDS = tuple(f.name for f in dataclasses.fields(DeploymentConfig) if f.name != "profile")
PROFILE_FIELDS = tuple(f.name for f in dataclasses.fields(RobotProfile))


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The fields `add_flags`'s flags set, as keyword overrides of `resolve` (the preset under "deployment")."""
    out = {k: getattr(args, k) for k in FIELDS + PROFILE_FIELDS if getattr(args, k, None) is not None}
    if out.get("close_threshold") == "off":
        out["close_threshold"] = None
    if getattr(args, "profile", None) is not None:
        out["profile"] = PROFILES[args.profile]
    if getattr(args, "deployment", None) is not None:
        out["deployment"] = args.deployment
    return out


def resolve(recorded: DeploymentConfig, deployment: str | None = None, **fields) -> DeploymentConfig:
    """`recorded` (or the preset `deployment`) with single fields replaced: the deployment's, `profile`
    (a `RobotProfile`), and the profile's own (`max_v`, `max_w`, `rate`) over that profile."""
    base = recorded if deployment is None else get_deployment(deployment)
    known = FIELDS + ("profile",) + PROFILE_FIELDS
    unknown = sorted(set(fields) - set(known))
    if unknown:
        raise ValueError(f"unknown deployment settings {unknown}; known: {', '.join(known)}")
    limits = {k: fields.pop(k) for k in PROFILE_FIELDS if k in fields}
    d = dataclasses.replace(base, **fields)
    return dataclasses.replace(d, profile=dataclasses.replace(d.profile, **limits)) if limits else d
