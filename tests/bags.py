"""Synthetic drives written as real ROS 2 bags (rosbags' writer): a camera and an odometry stream at
their own rates, as a robot records them (`drive_bag`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def pose_at(t: float, speed: float) -> tuple[float, float, float]:
    """A gentle arc at `speed` m/s, yaw 0.3 + 0.2 t rad: (x, y, yaw) at t seconds (closed form)."""
    w, y0 = 0.2, 0.3
    yaw = y0 + w * t
    return speed / w * (math.sin(yaw) - math.sin(y0)), -speed / w * (math.cos(yaw) - math.cos(y0)), yaw


def view(x: float, y: float, yaw: float) -> np.ndarray:
    """A 60 x 80 frame that changes smoothly with the pose (stripes shifting with position and heading)."""
    yy, xx = np.mgrid[0:60, 0:80].astype(np.float32)
    r = 127 + 100 * np.sin(xx / 6 + 3 * yaw + x)
    g = 127 + 100 * np.sin(yy / 5 + y)
    return np.stack([r, g, np.full_like(r, 60 + 40 * math.sin(x + y))], -1).astype(np.uint8)


def drive_bag(path: Path, seconds: float, camera_hz: float, odom_hz: float = 50.0, speed: float = 0.3,
              t0: float = 0.0, image_topic: str = "/camera", raw: bool = False, base_ns: int = 10**9,
              first_frame_ns: int | None = None, empty_frame: int | None = None) -> None:
    """A ROS 2 (sqlite3) bag: `image_topic` `CompressedImage` (JPEG; `raw`: `Image` rgb8) at `camera_hz`,
    the first frame received at `first_frame_ns` if given (a clock set after recording began),
    frame `empty_frame` of height 0, the clock starting at `base_ns`; /odom `Odometry` at
    `odom_hz`, `seconds` long, the robot driving the arc of `pose_at` from time `t0`."""
    import cv2
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    msgs = [(k / camera_hz, "cam") for k in range(int(seconds * camera_hz))] + \
           [(k / odom_hz, "odom") for k in range(int(seconds * odom_hz))]
    with Writer(path, version=9) as writer:
        image_type = "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage"
        cam = writer.add_connection(image_topic, image_type, typestore=ts)
        frame = 0
        od = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for t, what in sorted(msgs):
            ns = base_ns + int(round(t * 1e9))
            if what == "cam" and frame == 0 and first_frame_ns is not None:
                ns = first_frame_ns
            stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="base")
            x, y, yaw = pose_at(t0 + t, speed)
            if what == "cam":
                rgb = view(x, y, yaw)[:0] if frame == empty_frame else view(x, y, yaw)
                if raw:
                    msg = T["sensor_msgs/msg/Image"](header=header, height=rgb.shape[0], width=rgb.shape[1],
                                                     encoding="rgb8", is_bigendian=0, step=rgb.shape[1] * 3,
                                                     data=rgb.reshape(-1))
                else:
                    jpg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]))[1]
                    msg = T["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg", data=jpg.reshape(-1))
                writer.write(cam, ns, ts.serialize_cdr(msg, image_type))
                frame += 1
                continue
            q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q)
            cov, zero = np.zeros(36), T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            msg = T["nav_msgs/msg/Odometry"](
                header=header, child_frame_id="base",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov))
            writer.write(od, ns, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
