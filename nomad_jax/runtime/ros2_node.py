"""A thin ROS 2 adapter over `RobotLoop` (the node itself runs only where `rclpy` exists).

    python -m nomad_jax.runtime.ros2_node --checkpoint DIR [--mode explore [--goal IMAGE] | navigate --topomap DIR]
        [--image-topic /usb_cam/image_raw] [--waypoint-topic /waypoint] [--cmd-vel-topic /cmd_vel]
        [--odom-topic /odom] [deployment flags: --profile locobot --radius 4 ...]

Image messages feed the loop with their header stamps; a timer at the deployment's robot rate runs one tick
(`explore`: undirected, or with `--goal` goal search over an online exploration graph; `navigate`:
topological navigation over the map's images) and publishes the waypoint (metres, robot frame), the
controller's Twist and whether the goal node is reached. The deployment is the checkpoint's recorded one;
the flags override single fields. CHECKPOINT may be an export (ONNX Runtime or StableHLO). All logic lives
in `build_loop` and `RobotLoop`, which run and are tested without ROS.
"""

from __future__ import annotations

import argparse

import numpy as np

from nomad_jax.deployment import add_flags, overrides
from nomad_jax.runtime.loop import RobotLoop


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8 or yuv-free 3-channel encodings) -> uint8 (H, W, 3) RGB."""
    arr = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :msg.width * 3]
    arr = arr.reshape(msg.height, msg.width, 3)
    return arr[:, :, ::-1].copy() if msg.encoding == "bgr8" else arr.copy()


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.runtime.ros2_node", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--mode", choices=("explore", "navigate"), default="explore")
    ap.add_argument("--topomap", help="directory of 0.png ... N-1.png (navigate mode)")
    ap.add_argument("--goal", help="goal image to search for (explore mode)")
    ap.add_argument("--seed", type=int, default=0, help="the diffusion noise's seed")
    ap.add_argument("--image-topic", default="/usb_cam/image_raw")
    ap.add_argument("--waypoint-topic", default="/waypoint")
    ap.add_argument("--cmd-vel-topic", default="/cmd_vel_mux/input/navi")
    ap.add_argument("--odom-topic", help="nav_msgs/Odometry: the base's position (needed with --recovery on)")
    add_flags(ap)
    args = ap.parse_args(argv)
    if args.mode == "navigate" and not args.topomap:
        ap.error("--mode navigate needs --topomap DIR")
    return args


def build_loop(args: argparse.Namespace) -> RobotLoop:
    """The node's loop from its command line, its episode started (seed `--seed`, episode 0)."""
    from nomad_jax.runtime.policy import Policy
    from nomad_jax.runtime.topomap import load_map

    policy = Policy.from_checkpoint(args.checkpoint, seed=args.seed, overrides=overrides(args))
    if policy.deployment.recovery and not args.odom_topic:
        raise ValueError("--recovery on needs --odom-topic (the base's odometry)")
    loop = RobotLoop(policy)
    goal = None
    if args.mode == "explore" and args.goal:
        from PIL import Image as PILImage

        goal = np.asarray(PILImage.open(args.goal).convert("RGB"))
    loop.start(load_map(args.topomap) if args.mode == "navigate" else None, goal, episode=0)
    return loop


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        import rclpy
        from geometry_msgs.msg import Twist
        from sensor_msgs.msg import Image
        from std_msgs.msg import Bool, Float32MultiArray
    except ImportError as e:  # pragma: no cover - only on robots
        raise SystemExit(f"error: the ROS 2 node needs rclpy (a sourced ROS 2 install): {e}") from None
    loop = build_loop(args)
    rclpy.init()
    node = rclpy.create_node("nomad_jax")
    node.get_logger().info(f"{args.checkpoint}: {loop.policy.metres_per_unit:.4g} m per unit, deployment "
                           f"{loop.deployment}")
    odom = {"xy": None}

    def on_image(msg) -> None:
        try:
            loop.observe(image_to_array(msg), msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        except ValueError as e:
            node.get_logger().warning(f"dropped frame: {e}")

    def on_odom(msg) -> None:
        odom["xy"] = (msg.pose.pose.position.x, msg.pose.pose.position.y)

    pub_wp = node.create_publisher(Float32MultiArray, args.waypoint_topic, 1)
    pub_cmd = node.create_publisher(Twist, args.cmd_vel_topic, 1)
    pub_done = node.create_publisher(Bool, "/topoplan/reached_goal", 1)

    def tick() -> None:
        if loop.frame is None or (loop.recovery is not None and odom["xy"] is None):
            return
        cmd = loop.tick(odom["xy"])
        if cmd.waypoint is not None:
            pub_wp.publish(Float32MultiArray(data=[float(x) for x in cmd.waypoint]))
        twist = Twist()
        twist.linear.x, twist.angular.z = cmd.v, cmd.w
        pub_cmd.publish(twist)
        pub_done.publish(Bool(data=bool(cmd.reached)))

    node.create_subscription(Image, args.image_topic, on_image, 1)
    if args.odom_topic:
        from nav_msgs.msg import Odometry

        node.create_subscription(Odometry, args.odom_topic, on_odom, 1)
    node.create_timer(loop.profile.dt, tick)
    rclpy.spin(node)


if __name__ == "__main__":
    main()
