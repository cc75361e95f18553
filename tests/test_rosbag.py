"""ROS bags -> RLDS: real bags written with rosbags' writers (ROS 1, ROS 2 sqlite3 and MCAP), converted,
and read back through the training pipeline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

RATE = 20  # Hz of the recorded camera and odometry; the conversion keeps 4 Hz
SPEED = 0.5  # m/s


def _trajectory(n: int, still: tuple[int, int] | None = None):
    """Poses at RATE Hz along a gentle arc; optionally standing still over ticks [a, b)."""
    x, y, yaw, out = 0.0, 0.0, 0.3, []
    for i in range(n):
        out.append((x, y, yaw))
        if still and still[0] <= i < still[1]:
            continue
        yaw += 0.2 / RATE
        x += SPEED / RATE * math.cos(yaw)
        y += SPEED / RATE * math.sin(yaw)
    return out


def _frame(i: int) -> np.ndarray:
    """A 48x64 frame that is smooth (JPEG keeps it within a few levels) and different per tick."""
    yy, xx = np.mgrid[0:48, 0:64]
    return np.stack([xx * 3, yy * 4, np.full_like(xx, 20 + i)], -1).astype(np.uint8)  # i < 230


def _jpeg(i: int) -> bytes:
    import cv2

    return cv2.imencode(".jpg", np.ascontiguousarray(_frame(i)[:, :, ::-1]))[1].tobytes()


def write_bag(path: Path, *, kind: str = "ros2", compressed: bool = False, n: int = 200, gap: tuple[int, int] | None = None,
              still: tuple[int, int] | None = None, odom: bool = True, odom_type: str = "nav_msgs/msg/Odometry"):
    """A bag with /camera (Image or CompressedImage) and /odom, both at RATE Hz; no messages at all over
    the ticks in `gap`. Returns the poses written."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    T = ts.types
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, ser = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    poses = _trajectory(n, still)
    img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        cam = writer.add_connection("/camera", img_type, typestore=ts)
        od = writer.add_connection("/odom", odom_type, typestore=ts) if odom else None
        for i, (x, y, yaw) in enumerate(poses):
            if gap and gap[0] <= i < gap[1]:
                continue
            t = 10**9 + i * 10**9 // RATE
            stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            header = T["std_msgs/msg/Header"](**({"seq": i} if kind == "ros1" else {}), stamp=stamp, frame_id="cam")
            rgb = _frame(i)
            if compressed:
                data = np.frombuffer(_jpeg(i), np.uint8)
                msg = T[img_type](header=header, format="rgb8; jpeg compressed bgr8", data=data)
            else:
                bgr = np.ascontiguousarray(rgb[:, :, ::-1])
                msg = T[img_type](header=header, height=48, width=64, encoding="bgr8", is_bigendian=0, step=64 * 3,
                                  data=bgr.reshape(-1))
            writer.write(cam, t, ser(msg, img_type))
            if od is None:
                continue
            if odom_type != "nav_msgs/msg/Odometry":  # the wrong type on the odometry topic
                writer.write(od, t, ser(T[odom_type](data=1.0), odom_type))
                continue
            q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q)
            cov = np.zeros(36)
            zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            msg = T["nav_msgs/msg/Odometry"](
                header=header, child_frame_id="base",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov))
            writer.write(od, t, ser(msg, "nav_msgs/msg/Odometry"))
    return poses


@pytest.mark.parametrize("kind,compressed", [("ros1", False), ("ros2", True), ("mcap", False)])
def test_round_trip_through_conversion_and_pipeline(kind, compressed, tmp_path):
    """Frames at 4 Hz, poses within 1 mm, yaw within 1e-6 rad, images equal after decoding (a JPEG
    CompressedImage is stored byte for byte; a raw Image within JPEG quality 95), and the pipeline's
    labels recomputed from the recorded odometry."""
    from nomad_jax.data.convert import convert_bags
    from nomad_jax.data.pipeline import trajectories
    from nomad_jax.data.registry import resolve
    from nomad_jax.data.rosbag import Topics

    bag = tmp_path / ("drive.bag" if kind == "ros1" else "drive")
    poses = write_bag(bag, kind=kind, compressed=compressed, n=200)
    out = tmp_path / "rlds"
    rep = convert_bags([bag], out, dataset_name="myrobot", topics=Topics(("/camera",), ("/odom",), resize=None),
                       train_fraction=1.0, progress=False)
    assert rep["skipped"] == {} and rep["num_steps"] == {"train": 40}  # 10 s at 4 Hz
    assert rep["metric_waypoint_spacing"] == pytest.approx(SPEED / 4, rel=1e-3)
    spec = resolve(str(out))
    assert spec.metric_waypoint_spacing == pytest.approx(SPEED / 4, rel=1e-3)
    ep = next(iter(trajectories(spec, "train").dataset.as_numpy_iterator()))
    kept = np.arange(0, 200, RATE // 4)
    want = np.array([poses[i] for i in kept])
    np.testing.assert_allclose(ep["position"], want[:, :2], atol=1e-3)
    np.testing.assert_allclose(ep["yaw"].reshape(-1), want[:, 2], atol=1e-6)
    import cv2

    for k in (0, 17, 39):
        if compressed:
            assert ep["images"][k] == _jpeg(int(kept[k]))
        got = cv2.imdecode(np.frombuffer(ep["images"][k], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        err = lambda i: np.abs(got.astype(int) - _frame(i)).mean()  # noqa: E731
        assert err(int(kept[k])) < 1.0 < err(int(kept[k]) + RATE // 4)  # this frame, not the next one
    # Training samples: labels equal those computed from the poses the bag recorded.
    from nomad_jax.config import get_model_config
    from nomad_jax.data.labels import LabelSpec, compute_labels
    from nomad_jax.data.pipeline import DataConfig, iterate
    from nomad_jax.data.registry import resolve

    cfg = DataConfig(datasets=(str(out),), shuffle_buffer=16, negative_buffer=8)
    b = next(iterate(cfg, get_model_config("tiny"), "train", 4, seed=0))
    labels = LabelSpec.of(cfg, get_model_config("tiny"), resolve(str(out)))
    assert labels.metric_waypoint_spacing == rep["metric_waypoint_spacing"]
    for i in range(4):
        neg = bool(b["goal_is_negative"][i])
        lab = compute_labels(want[:, :2], want[:, 2], int(b["time"][i]), int(b["time"][i] if neg else b["goal_time"][i]),
                             neg, labels)
        np.testing.assert_allclose(b["actions"][i], lab["actions"], atol=1e-4)
        assert b["distance"][i] == lab["distance"]


def test_gaps_and_standing_still_cut_trajectories(tmp_path):
    from nomad_jax.data.rosbag import Topics, plan_bag

    bag = tmp_path / "drive"
    write_bag(bag, n=400, gap=(100, 140), still=(250, 300))  # 2 s without messages, 2.5 s standing still
    segs = plan_bag(bag, Topics(("/camera",), ("/odom",)))
    lengths = [len(s.stamps) for s in segs]
    assert len(segs) == 3 and sum(lengths) <= 400 // 5 - 8 and min(lengths) >= 2
    for s in segs:
        step = np.diff(s.stamps)
        assert np.all(step == 10**9 // 4)  # 4 Hz inside a trajectory
        assert np.all(np.linalg.norm(np.diff(s.position, axis=0), axis=1) > 0.1)  # 0.125 m per frame


def test_bad_bags_are_named_and_the_others_convert(tmp_path, capsys):
    from nomad_jax.data.convert import main

    good = tmp_path / "good.bag"
    write_bag(good, kind="ros1", n=120)
    no_odom = tmp_path / "no_odom.bag"
    write_bag(no_odom, kind="ros1", n=40, odom=False)
    wrong = tmp_path / "wrong_type.bag"
    write_bag(wrong, kind="ros1", n=40, odom_type="std_msgs/msg/Float64")
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(good.read_bytes()[:5000])
    out = tmp_path / "rlds"
    assert main(["rosbag", str(good), str(no_odom), str(wrong), str(truncated), str(out), "--dataset-name", "mine",
                 "--image-topic", "/camera", "--odom-topic", "/odom", "--train-fraction", "1"]) == 0
    err = capsys.readouterr().err
    assert f"{no_odom}: no odometry topic /odom; the bag has: /camera (sensor_msgs/msg/Image)" in err
    assert f"{wrong}: odometry topic /odom carries std_msgs/msg/Float64, expected nav_msgs/msg/Odometry" in err
    assert f"{truncated}: unreadable bag" in err
    assert (out / "dataset_info.json").is_file()
    # Nothing usable at all: refused, and nothing appears as OUT.
    assert main(["rosbag", str(no_odom), str(tmp_path / "none"), "--dataset-name", "x", "--robot", "locobot"]) == 2
    assert "nothing to convert" in capsys.readouterr().err and not (tmp_path / "none").exists()


def test_robot_table_and_topomap_from_a_bag(tmp_path):
    from nomad_jax.data.rosbag import load_robots
    from nomad_jax.data.topomap import main

    robots = load_robots()
    assert {"tartan_drive", "scand", "locobot", "sacson"} <= set(robots)
    assert robots["tartan_drive"].angle_offset == pytest.approx(math.pi / 2)
    bag = tmp_path / "route"
    write_bag(bag, kind="mcap", compressed=True, n=100)  # 5 s
    assert main(["--bag", str(bag), "--image-topic", "/camera", "--every-s", "1.0", "--out", str(tmp_path / "map")]) == 0
    nodes = sorted((tmp_path / "map").glob("*.png"))
    assert len(nodes) == 5


@pytest.mark.parametrize("camera_hz, rate", [(10.0, 10 / 3), (15.0, 3.75)])
def test_kept_frames_are_evenly_spaced_at_the_default_rate(tmp_path, camera_hz, rate):
    """By default the rate divides the camera's (every 3rd frame of 10 Hz, every 4th of 15 Hz): the kept
    frames are within 10 % of their mean spacing, which the conversion records; a rate that does not
    divide it (4 Hz from 10 Hz) gives 0.2 / 0.3 s gaps and says so with the numbers."""
    from bags import drive_bag

    from nomad_jax.data.convert import convert_bags
    from nomad_jax.data.registry import resolve
    from nomad_jax.data.rosbag import Sampling, Topics

    bag = tmp_path / "drive"
    drive_bag(bag, seconds=12, camera_hz=camera_hz, odom_hz=50)
    topics = Topics(("/camera",), ("/odom",))
    rep = convert_bags([bag], tmp_path / "even", dataset_name="mine", topics=topics, train_fraction=1.0,
                       progress=False)
    lo, hi = rep["frame_period_spread_s"]
    assert rep["rate_hz"] == [round(rate, 3)] and rep["camera_hz"] == [camera_hz]
    assert rep["frame_period_s"] == pytest.approx(1 / rate, rel=0.01)
    assert 0.9 * rep["frame_period_s"] <= lo <= hi <= 1.1 * rep["frame_period_s"] and "frame_spacing" not in rep["warnings"]
    assert resolve(str(tmp_path / "even")).frame_period_s == pytest.approx(1 / rate, rel=0.01)
    if camera_hz == 10.0:
        rep = convert_bags([bag], tmp_path / "uneven", dataset_name="mine", topics=topics, train_fraction=1.0,
                           sampling=Sampling(rate_hz=4.0), progress=False)
        assert rep["frame_period_spread_s"] == pytest.approx([0.2, 0.3], abs=1e-6)
        assert "kept frames are 0.200 ... 0.300 s apart" in rep["warnings"]["frame_spacing"]


def test_one_drive_is_split_by_time_and_says_so(tmp_path):
    from bags import drive_bag

    from nomad_jax.data.convert import convert_bags
    from nomad_jax.data.rosbag import Topics

    bag = tmp_path / "drive"
    drive_bag(bag, seconds=30, camera_hz=10, odom_hz=50)
    rep = convert_bags([bag], tmp_path / "one", dataset_name="mine", topics=Topics(("/camera",), ("/odom",)),
                       progress=False)
    assert rep["splits"] == {"train": ["drive_0"], "test": ["drive_0_end"]}
    n = rep["num_steps"]["train"] + rep["num_steps"]["test"]
    assert rep["num_steps"]["train"] == round(0.8 * n) and rep["warnings"]["split"].startswith("one trajectory")
