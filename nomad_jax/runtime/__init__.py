"""The robot runtime: a torch- and TensorFlow-free policy over raw camera frames, topological navigation,
exploration, the waypoint controller and the tick loop a robot and the simulator both run. Units: metres
and radians in the robot frame (x forward, y left)."""

from nomad_jax.deployment import DEPLOYMENTS, DeploymentConfig, RobotProfile
from nomad_jax.runtime.controller import waypoint_to_command
from nomad_jax.runtime.loop import Command, RobotLoop
from nomad_jax.runtime.policy import ContextQueue, Policy
from nomad_jax.runtime.topomap import TopoNavigator

__all__ = ["Policy", "ContextQueue", "TopoNavigator", "RobotLoop", "Command", "DeploymentConfig", "DEPLOYMENTS",
           "RobotProfile", "waypoint_to_command"]
