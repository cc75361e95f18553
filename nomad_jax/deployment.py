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

from nomad_jax.cli import add_setting_flags, setting_values
from nomad_jax.config import (
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    SWITCH,
    check_settings,
    from_dict,
    setting,
)


@dataclasses.dataclass(frozen=True)
class RobotProfile:
    """Limits and rate of a robot. The default is the reference deployment's LoCoBot (robot.yaml)."""

    max_v: float = setting(0.2, POSITIVE, "the robot's top speed (over --profile)", metavar="M/S")
    max_w: float = setting(0.4, POSITIVE, "the robot's top turn rate (over --profile)", metavar="RAD/S")
    # the reference's DT = 1 / rate
    rate: float = setting(4.0, POSITIVE, "policy ticks per second (over --profile)", metavar="HZ")

    def __post_init__(self):
        check_settings(self, "RobotProfile.")

    @property
    def dt(self) -> float:
        """Seconds per tick."""
        return 1.0 / self.rate


# `sim`: the simulator's differential-drive base (`sim.world.World` steps it at this rate).
PROFILES = {"locobot": RobotProfile(), "sim": RobotProfile(max_v=0.4, max_w=1.2, rate=4.0)}


@dataclasses.dataclass(frozen=True)
class DeploymentConfig:
    """The settings of one deployment (docs/runtime.md, "Deployment settings"); each is a flag of the
    commands that drive a checkpoint (`add_flags`)."""

    radius: int = setting(4, POSITIVE_INT, "localisation window: map nodes either side of the last localised one")
    subgoal_ahead: int = setting(1, POSITIVE_INT, "nodes past the localised one to head for")
    close_threshold: float | None = setting(
        3.0, POSITIVE, "predicted steps within which the closest node counts as reached and the robot heads "
        "past it ('off': always past it)", off=True)
    detect_threshold: float = setting(
        4.0, POSITIVE, "exploration: predicted steps to the goal image under which the robot heads for it")
    goal_hold: int = setting(0, NON_NEGATIVE_INT, "exploration: ticks the robot keeps heading for the goal after a "
                             "detection", metavar="TICKS")
    revisit: int = setting(0, NON_NEGATIVE_INT, "exploration: older graph nodes outside the neighbourhood compared "
                           "each tick, in turn, so loops close", metavar="NODES")
    stop_at_goal: bool = setting(True, SWITCH, "navigation: zero velocity while localised at the goal node")
    recovery: bool = setting(False, SWITCH, "turn in place when driving on does not move the base (needs "
                             "odometry; runtime.recovery)")
    orient: bool = setting(False, SWITCH, "navigation: turn once in place first, then face the heading that sees "
                           "the route")
    guidance: float = setting(1.0, NON_NEGATIVE, "classifier-free guidance of goal-conditioned samples (1: none)",
                              metavar="W")
    resample_noise: bool = setting(True, SWITCH, "fresh diffusion noise every tick (off: one draw per episode)")
    profile: RobotProfile = RobotProfile()

    def __post_init__(self):
        check_settings(self, "deployment.")
        if not 1 <= self.subgoal_ahead <= self.radius + 1:
            raise ValueError(f"deployment.subgoal_ahead must be in 1 ... radius + 1 = {self.radius + 1} (the "
                             f"localisation window's last node), got {self.subgoal_ahead}")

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
def add_flags(ap: argparse.ArgumentParser) -> None:
    """The flags that override single fields of a checkpoint's recorded deployment (unset: recorded)."""
    g = ap.add_argument_group("deployment (defaults: the checkpoint's recorded settings; docs/runtime.md)")
    g.add_argument("--deployment", choices=sorted(DEPLOYMENTS), help="start from this preset instead")
    g.add_argument("--profile", choices=sorted(PROFILES), help="robot limits and rate")
    add_setting_flags(g, RobotProfile)
    add_setting_flags(g, DeploymentConfig)


FIELDS = tuple(f.name for f in dataclasses.fields(DeploymentConfig) if f.name != "profile")
PROFILE_FIELDS = tuple(f.name for f in dataclasses.fields(RobotProfile))


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The fields `add_flags`'s flags set, as keyword overrides of `resolve` (the preset under "deployment")."""
    out = setting_values(args, FIELDS + PROFILE_FIELDS)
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
