"""The ROS 2 node: a thin adapter over `RobotLoop` (it runs where `rclpy` exists; `--check` runs anywhere).

    python -m nomad_jax.runtime.ros2_node --checkpoint DIR [--mode explore [--goal IMAGE] | navigate --topomap DIR]
        [--image-topic T] [--cmd-vel-topic T] [--odom-topic T] [deployment flags: --profile locobot ...] [--check]

Camera messages (`sensor_msgs/Image` in rgb8, bgr8, rgba8, bgra8, mono8, yuv422, or `CompressedImage`
JPEG / PNG: a topic ending in /compressed, or `--image-transport compressed`) feed the loop with their
header stamps; a timer at the deployment's rate runs one tick (`explore`: undirected, or with `--goal`
goal search over an online exploration graph; `navigate`: topological navigation over the map's images)
and publishes the controller's Twist, the waypoint (metres, robot frame) and whether the goal node is
reached. The deployment is the checkpoint's recorded one; the flags override single fields. CHECKPOINT
may be an export (ONNX Runtime: the robot install). `--check` loads everything, builds the loop, prints
what the node would run with and exits, without ROS. All logic lives in `build_loop` and `RobotLoop`,
which run and are tested without ROS.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from nomad_jax.deployment import add_flags, overrides
from nomad_jax.ros_images import UnsupportedEncoding, compressed_to_array, image_to_array
from nomad_jax.runtime.loop import RobotLoop


@dataclasses.dataclass(frozen=True)
class Topics:
    """The node's topics: every default in this one place (`--help` shows them)."""

    image: str = "/usb_cam/image_raw"  # the camera (the reference LoCoBot's usb_cam)
    cmd_vel: str = "/cmd_vel"  # geometry_msgs/Twist to the base
    odom: str | None = None  # nav_msgs/Odometry of the base (needed with --recovery on)
    waypoint: str = "/waypoint"  # std_msgs/Float32MultiArray [x, y] m, robot frame
    reached: str = "/topoplan/reached_goal"  # std_msgs/Bool: localised at the goal node

    def transport(self, chosen: str | None = None) -> str:
        """"compressed" (sensor_msgs/CompressedImage) or "raw" (sensor_msgs/Image): as chosen, else by the
        image_transport naming rule (a topic ending in /compressed)."""
        return chosen or ("compressed" if self.image.rstrip("/").endswith("/compressed") else "raw")


TOPIC_HELP = {"image": "camera topic", "cmd_vel": "velocity commands to the base (geometry_msgs/Twist)",
              "odom": "the base's odometry (nav_msgs/Odometry; needed with --recovery on)",
              "waypoint": "the waypoint driven to, [x, y] metres (std_msgs/Float32MultiArray)",
              "reached": "whether the goal node is reached (std_msgs/Bool)"}


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.runtime.ros2_node", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="an export (ONNX Runtime), a model directory, a workdir, or "
                    "a policy server's ws://HOST:PORT (nomad_jax.serve; its token from $NOMAD_SERVER_TOKEN)")
    ap.add_argument("--mode", choices=("explore", "navigate"), default="explore", help="(default: %(default)s)")
    ap.add_argument("--topomap", help="directory of 0.png ... N-1.png (navigate mode)")
    ap.add_argument("--goal", help="goal image to search for (explore mode)")
    ap.add_argument("--seed", type=int, default=0, help="the diffusion noise's seed (default: %(default)s)")
    defaults = Topics()
    for f in dataclasses.fields(Topics):
        ap.add_argument(f"--{f.name.replace('_', '-')}-topic", dest=f"{f.name}_topic", metavar="TOPIC",
                        default=getattr(defaults, f.name),
                        help=f"{TOPIC_HELP[f.name]} (default: {getattr(defaults, f.name) or 'none'})")
    ap.add_argument("--image-transport", choices=("raw", "compressed"),
                    help="sensor_msgs/Image or CompressedImage (default: compressed for a topic ending in "
                         "/compressed, else raw)")
    ap.add_argument("--check", action="store_true", help="load the checkpoint, build the loop, print what the node "
                    "would run with (topics, rate, limits, deployment) and exit; needs no ROS")
    add_flags(ap)
    args = ap.parse_args(argv)
    if args.mode == "navigate" and not args.topomap:
        ap.error("--mode navigate needs --topomap DIR")
    if args.mode == "explore" and args.topomap:
        ap.error("--topomap is for --mode navigate")
    return args


def topics_of(args: argparse.Namespace) -> Topics:
    return Topics(**{f.name: getattr(args, f"{f.name}_topic") for f in dataclasses.fields(Topics)})


def build_loop(args: argparse.Namespace) -> RobotLoop:
    """The node's loop from its command line, its episode started (seed `--seed`, episode 0)."""
    from nomad_jax.runtime.policy import Policy
    from nomad_jax.runtime.topomap import load_map, read_image

    policy = Policy.from_checkpoint(args.checkpoint, seed=args.seed, overrides=overrides(args))
    if policy.deployment.recovery and not args.odom_topic:
        raise ValueError("--recovery on needs --odom-topic (the base's odometry)")
    loop = RobotLoop(policy)
    goal = read_image(args.goal, "--goal") if args.mode == "explore" and args.goal else None
    loop.start(load_map(args.topomap) if args.mode == "navigate" else None, goal, episode=0)
    return loop


def describe(args: argparse.Namespace, loop: RobotLoop) -> str:
    """What the node runs with, resolved: the checkpoint and its backend, topics, rate, limits, deployment."""
    t, p, d = topics_of(args), loop.profile, loop.deployment
    image_type = "sensor_msgs/CompressedImage" if t.transport(args.image_transport) == "compressed" \
        else "sensor_msgs/Image"
    what = (f"navigate a map of {len(loop.map)} nodes ({args.topomap})" if loop.map else
            f"goal search for {args.goal}" if loop.goal is not None else "explore (goal hidden)")
    lines = [f"checkpoint: {args.checkpoint} ({loop.policy.graphs.backend}), "
             f"{loop.policy.metres_per_unit:.4g} m per unit",
             f"mode: {what}",
             f"subscribes: {t.image} ({image_type})" + (f", {t.odom} (nav_msgs/Odometry)" if t.odom else ""),
             f"publishes: {t.cmd_vel} (geometry_msgs/Twist), {t.waypoint} (std_msgs/Float32MultiArray), "
             f"{t.reached} (std_msgs/Bool)",
             f"rate: {p.rate:g} Hz; limits: max_v {p.max_v:g} m/s, max_w {p.max_w:g} rad/s",
             "deployment: " + ", ".join(f"{k}={v}" for k, v in d.to_dict().items() if k != "profile")]
    return "\n".join(lines)


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        if args.check:
            print(describe(args, build_loop(args)))
            return
        run(args)
    except (OSError, ValueError, ImportError) as e:
        raise SystemExit(f"error: {e}") from None


def run(args: argparse.Namespace) -> None:  # pragma: no cover - needs a sourced ROS 2 install
    try:
        import rclpy
        from geometry_msgs.msg import Twist
        from sensor_msgs.msg import CompressedImage, Image
        from std_msgs.msg import Bool, Float32MultiArray
    except ImportError as e:
        raise ImportError(f"the ROS 2 node needs rclpy (a sourced ROS 2 install): {e}; --check runs without it") \
            from None
    loop, topics = build_loop(args), topics_of(args)
    compressed = topics.transport(args.image_transport) == "compressed"
    rclpy.init()
    node = rclpy.create_node("nomad_jax")
    for line in describe(args, loop).splitlines():
        node.get_logger().info(line)
    odom, refused = {"xy": None}, []

    def on_image(msg) -> None:
        try:
            frame = compressed_to_array(msg) if compressed else image_to_array(msg)
            loop.observe(frame, msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        except UnsupportedEncoding as e:  # every frame would be the same: say it once and stop
            refused.append(str(e))
            rclpy.try_shutdown()
        except ValueError as e:
            node.get_logger().warning(f"dropped frame: {e}", throttle_duration_sec=5.0)

    def on_odom(msg) -> None:
        odom["xy"] = (msg.pose.pose.position.x, msg.pose.pose.position.y)

    pub_cmd = node.create_publisher(Twist, topics.cmd_vel, 1)
    pub_wp = node.create_publisher(Float32MultiArray, topics.waypoint, 1)
    pub_done = node.create_publisher(Bool, topics.reached, 1)

    def tick() -> None:
        if loop.frame is None or (loop.recovery is not None and odom["xy"] is None):
            return
        cmd = loop.tick(odom["xy"])
        if cmd.waypoint is not None:
            pub_wp.publish(Float32MultiArray(data=[float(x) for x in cmd.waypoint]))
        twist = Twist()
        twist.linear.x, twist.angular.z = float(cmd.v), float(cmd.w)
        pub_cmd.publish(twist)
        pub_done.publish(Bool(data=bool(cmd.reached)))

    node.create_subscription(CompressedImage if compressed else Image, topics.image, on_image, 1)
    if topics.odom:
        from nav_msgs.msg import Odometry

        node.create_subscription(Odometry, topics.odom, on_odom, 1)
    node.create_timer(loop.profile.dt, tick)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        pub_cmd.publish(Twist())  # the base is left stopped
        rclpy.try_shutdown()
    if refused:
        print(f"error: {topics.image}: {refused[0]}", file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
