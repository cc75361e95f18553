"""A thin ROS 2 adapter over the runtime (importable only where `rclpy` exists).

    python -m nomad_jax.runtime.ros2_node --checkpoint DIR [--mode explore [--goal IMAGE] | navigate --topomap DIR]
        [--image-topic /usb_cam/image_raw] [--waypoint-topic /waypoint] [--cmd-vel-topic /cmd_vel]
        [--profile locobot]

Image messages feed `Policy.observe` with their header stamps; a timer at the profile's rate runs one
tick (`explore`; with `--goal`, goal search over an online exploration graph (`Explorer`); or
topological `navigate` over the map's images) and publishes the waypoint (metres, robot frame) and the
controller's Twist. CHECKPOINT may be an ONNX export (ONNX Runtime, no JAX). All logic lives in `Policy`,
`Explorer`, `TopoNavigator` and `waypoint_to_command`, which are tested without ROS.
"""

from __future__ import annotations

import argparse

import numpy as np

try:
    import rclpy
    from geometry_msgs.msg import Twist
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    from std_msgs.msg import Bool, Float32MultiArray
except ImportError as e:  # pragma: no cover - only on robots
    raise ImportError("nomad_jax.runtime.ros2_node needs ROS 2 (rclpy); the runtime itself does not") from e

from nomad_jax.runtime.controller import PROFILES, waypoint_to_command
from nomad_jax.runtime.exploration import Explorer
from nomad_jax.runtime.policy import Policy
from nomad_jax.runtime.topomap import TopoNavigator, load_map


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8 or yuv-free 3-channel encodings) -> uint8 (H, W, 3) RGB."""
    arr = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :msg.width * 3]
    arr = arr.reshape(msg.height, msg.width, 3)
    return arr[:, :, ::-1].copy() if msg.encoding == "bgr8" else arr.copy()


class NoMaDNode(Node):
    def __init__(self, args):
        super().__init__("nomad_jax")
        self.policy = Policy.from_checkpoint(args.checkpoint)
        self.profile = PROFILES[args.profile]
        from PIL import Image as PILImage

        self.map, self.explorer, self.frame = None, None, None
        if args.mode == "explore" and args.goal:
            self.goal = np.asarray(PILImage.open(args.goal).convert("RGB"))
            self.explorer = Explorer(self.policy)
        if args.mode == "navigate":
            self.map = load_map(args.topomap)
            self.nav = TopoNavigator(len(self.map))
        self.create_subscription(Image, args.image_topic, self.on_image, 1)
        self.pub_wp = self.create_publisher(Float32MultiArray, args.waypoint_topic, 1)
        self.pub_cmd = self.create_publisher(Twist, args.cmd_vel_topic, 1)
        self.pub_done = self.create_publisher(Bool, "/topoplan/reached_goal", 1)
        self.create_timer(1.0 / self.profile.rate, self.tick)

    def on_image(self, msg) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        try:
            frame = image_to_array(msg)
            self.policy.observe(frame, stamp)
            self.frame = frame
        except ValueError as e:
            self.get_logger().warning(f"dropped frame: {e}")

    def tick(self) -> None:
        if self.frame is None:
            return
        reached = False
        if self.explorer is not None:
            out, _ = self.explorer.tick(self.frame, self.goal)
        elif self.map is None:
            out = self.policy.explore()
        else:
            out, reached = self.policy.navigate_map(self.nav, self.map)
        self.pub_wp.publish(Float32MultiArray(data=[float(x) for x in out.waypoint]))
        v, w = (0.0, 0.0) if reached else waypoint_to_command(*map(float, out.waypoint), self.profile)
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = v, w
        self.pub_cmd.publish(cmd)
        self.pub_done.publish(Bool(data=bool(reached)))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.runtime.ros2_node", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--mode", choices=("explore", "navigate"), default="explore")
    ap.add_argument("--topomap", help="directory of 0.png ... N-1.png (navigate mode)")
    ap.add_argument("--goal", help="goal image to search for (explore mode)")
    ap.add_argument("--image-topic", default="/usb_cam/image_raw")
    ap.add_argument("--waypoint-topic", default="/waypoint")
    ap.add_argument("--cmd-vel-topic", default="/cmd_vel_mux/input/navi")
    ap.add_argument("--profile", default="locobot", choices=sorted(PROFILES))
    args = ap.parse_args(argv)
    rclpy.init()
    rclpy.spin(NoMaDNode(args))


if __name__ == "__main__":
    main()
