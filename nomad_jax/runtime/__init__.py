"""The robot runtime: a torch- and TensorFlow-free policy over raw camera frames, topological navigation,
exploration and the waypoint controller. Units: metres and radians in the robot frame (x forward, y left)."""

from nomad_jax.runtime.controller import RobotProfile, waypoint_to_command
from nomad_jax.runtime.policy import ContextQueue, Policy
from nomad_jax.runtime.topomap import TopoNavigator

__all__ = ["Policy", "ContextQueue", "TopoNavigator", "RobotProfile", "waypoint_to_command"]
