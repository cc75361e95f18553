"""ROS 1 / ROS 2 bags -> trajectories of (frame, position, yaw), through `rosbags` (pure Python, no ROS).

A bag is read in two passes. `plan_bag` reads the odometry and only the *timestamps* of the image
messages, picks one image per 1/rate s (by the bag's receive time), pairs it with the nearest odometry
message and cuts the result into trajectories (`Segment`s). `segment_frames` then reads the chosen images
and decodes them. What is kept (docs/data.md):

- rate: by default the camera's rate divided by the whole number that brings it nearest to 4 Hz (a 10 Hz
  camera: every 3rd frame, 3.33 Hz; 15 Hz: every 4th, 3.75 Hz; 20 Hz: every 5th), so the kept frames are
  evenly spaced; `--rate R` asks for R instead;
- frame times: the image nearest to each tick of a 1/rate grid, within half a camera period (a gap in
  the image stream skips ticks rather than repeating a frame);
- pose: the odometry message nearest in time; a frame with no odometry within `max_odom_gap_s` is dropped;
- yaw: from the odometry quaternion, plus the robot's `angle_offset` (radians), wrapped to [-pi, pi);
- cuts: wherever consecutive kept frames are more than `max_gap_s` apart, and wherever the robot did not
  move forward (displacement along the previous heading < `min_forward_m`, the reference's
  `filter_backwards`); trajectories shorter than `min_frames` are dropped.

Bags: a ROS 1 `.bag` file, or a ROS 2 bag directory (sqlite3 `.db3` or MCAP, with its `metadata.yaml`;
a `.db3` / `.mcap` file inside one also works). Errors name the bag and the topic.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Iterator

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.data.tables import robots_file

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
ODOM_TYPE = "nav_msgs/msg/Odometry"


class BagError(ValueError):
    """A bag that cannot be converted; the message names the bag and what is wrong."""


@dataclasses.dataclass(frozen=True)
class Topics:
    """Where a robot's bags keep the camera and the odometry, and how to read them.

    image_topics / odom_topics: candidates, the first one a bag has is used. angle_offset: radians added
    to the odometry yaw (the camera's heading in the odometry frame). crop: centre crop to this aspect
    (width / height) before resizing; resize: (height, width) of the stored frames, or None for as recorded.
    """

    image_topics: tuple[str, ...]
    odom_topics: tuple[str, ...]
    angle_offset: float = 0.0
    crop: float | None = None
    resize: tuple[int, int] | None = CAMERA.image_size  # the size the simulator's frames are stored at

    def __post_init__(self):
        if not self.image_topics or not self.odom_topics:
            raise ValueError("an image topic and an odometry topic are needed (--image-topic, --odom-topic)")
        if not math.isfinite(self.angle_offset):
            raise ValueError(f"angle_offset must be a finite number of radians, got {self.angle_offset}")


TARGET_RATE_HZ = 4.0  # the rate of the data NoMaD was trained on


def auto_rate(camera_hz: float, target: float = TARGET_RATE_HZ) -> float:
    """The camera's rate divided by the whole number that brings it nearest to `target` (never above the
    camera's own): every kept frame is then the same number of camera frames after the last."""
    n = min(range(1, max(2, math.ceil(camera_hz / target) + 2)), key=lambda k: abs(camera_hz / k - target))
    return camera_hz / n


@dataclasses.dataclass(frozen=True)
class Sampling:
    rate_hz: float | None = None  # None: `auto_rate` of the camera
    max_gap_s: float = 1.0
    max_odom_gap_s: float = 0.25
    min_forward_m: float = 1e-5
    min_frames: int = 2

    def __post_init__(self):
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"--rate must be a finite number of Hz > 0, got {self.rate_hz}")


def load_robots(path: str | Path | None = None) -> dict[str, Topics]:
    """The robot table (the packaged `robots.json`, or the file `$NOMAD_ROBOTS` names: `data.tables`):
    name -> Topics. A robot of one's own is a row in a copy of it, no code needed."""
    path = robots_file() if path is None else path
    try:
        table = json.loads(Path(path).read_text())
        assert isinstance(table, dict)
    except (OSError, ValueError, AssertionError) as e:
        raise ValueError(f"the robot table {path} is not a readable JSON object of rows ({e or 'not an object'})") \
            from None
    fields = {f.name for f in dataclasses.fields(Topics)}
    out = {}
    for name, row in table.items():
        if name.startswith("_"):
            continue
        unknown = set(row) - fields
        if unknown:
            raise ValueError(f"{path}: robot {name!r} has unknown keys {sorted(unknown)}; known: {sorted(fields)}")
        row = dict(row)
        row["image_topics"], row["odom_topics"] = tuple(row["image_topics"]), tuple(row["odom_topics"])
        if row.get("resize") is not None:
            row["resize"] = tuple(row["resize"])
        out[name] = Topics(**row)
    return out


def robot_topics(name: str, path: str | Path | None = None) -> Topics:
    path = robots_file() if path is None else path
    robots = load_robots(path)
    if name not in robots:
        raise ValueError(f"--robot {name!r} is not in {path}; choose from {', '.join(sorted(robots))}, pass "
                         "--image-topic and --odom-topic, or add a row to a copy of that table named by $NOMAD_ROBOTS")
    return robots[name]


@dataclasses.dataclass(frozen=True)
class Segment:
    """One trajectory cut from a bag: the receive times (ns) of its image messages and their poses."""

    stamps: np.ndarray  # int64 (N,)
    position: np.ndarray  # float64 (N, 2), metres in the odometry frame
    yaw: np.ndarray  # float64 (N,), radians
    camera_hz: float = 0.0  # the bag's image rate (median)
    rate_hz: float = 0.0  # the rate frames were kept at

    def part(self, a: int, b: int) -> "Segment":
        return dataclasses.replace(self, stamps=self.stamps[a:b], position=self.position[a:b], yaw=self.yaw[a:b])


def _bag_path(path: Path) -> Path:
    """What AnyReader opens: a ROS 1 file, or a ROS 2 bag directory."""
    if path.is_file() and path.suffix in (".db3", ".mcap"):
        return path.parent
    return path


@contextlib.contextmanager
def _reading(path: Path):
    """An open AnyReader on `path`; whatever the reader fails with becomes one BagError naming the bag."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        with AnyReader([_bag_path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            yield reader
    except BagError:
        raise
    except _reader_errors() as e:
        raise BagError(f"{path}: unreadable bag ({type(e).__name__}: {e})") from None


def _image(reader, path: Path, conn, raw: bytes, topics: Topics, jpeg: bool, t: int):
    try:
        msg = reader.deserialize(raw, conn.msgtype)
        return frame_jpeg(msg, conn.msgtype, topics) if jpeg else process_image(decode_image(msg, conn.msgtype), topics)
    except (ValueError, AssertionError, KeyError) as e:  # a bad size, encoding or serialisation
        raise BagError(f"{path}: image topic {conn.topic}, the frame received at {_clock(t)}: {e}") from None


def _connection(reader, path: Path, candidates: tuple[str, ...], types: tuple[str, ...], what: str):
    by_topic = {c.topic: c for c in reader.connections}
    for topic in candidates:
        if topic in by_topic:
            conn = by_topic[topic]
            if conn.msgtype not in types:
                raise BagError(f"{path}: {what} topic {topic} carries {conn.msgtype}, expected {' or '.join(types)}")
            return conn
    have = ", ".join(f"{c.topic} ({c.msgtype})" for c in sorted(reader.connections, key=lambda c: c.topic)) or "none"
    raise BagError(f"{path}: no {what} topic {' or '.join(candidates)}; the bag has: {have}")


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _reader_errors() -> tuple[type[Exception], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1Error
    from rosbags.rosbag2 import ReaderError as Ros2Error

    return AnyReaderError, Ros1Error, Ros2Error, KeyError, EOFError, OSError, ValueError, AssertionError


def plan_bag(path: str | Path, topics: Topics, sampling: Sampling = Sampling()) -> list[Segment]:
    """Pass 1: the bag's trajectories (frame times and poses), without decoding any image."""
    path = Path(path)
    with _reading(path) as reader:
        image = _connection(reader, path, topics.image_topics, IMAGE_TYPES, "image")
        odom = _connection(reader, path, topics.odom_topics, (ODOM_TYPE,), "odometry")
        image_t, odom_t, odom_pose = [], [], []
        for conn, t, raw in reader.messages(connections=[image, odom]):
            if conn.id == image.id:
                image_t.append(t)
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            odom_t.append(t)
            odom_pose.append((p.x, p.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)))
    if not image_t:
        raise BagError(f"{path}: image topic {image.topic} has no messages")
    if not odom_t:
        raise BagError(f"{path}: odometry topic {odom.topic} has no messages")
    poses = np.asarray(odom_pose, np.float64)
    if not np.isfinite(poses).all():
        raise BagError(f"{path}: odometry topic {odom.topic} has NaN or infinite poses")
    return _segments(np.asarray(image_t, np.int64), np.asarray(odom_t, np.int64), poses, topics, sampling,
                     f"{path}: image topic {image.topic}")


def _nearest(sorted_t: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index into `sorted_t` of the time nearest each query (the one before on a tie)."""
    after = np.searchsorted(sorted_t, queries)
    lo, hi = np.clip(after - 1, 0, len(sorted_t) - 1), np.clip(after, 0, len(sorted_t) - 1)
    return np.where(np.abs(sorted_t[lo] - queries) <= np.abs(sorted_t[hi] - queries), lo, hi)


CLOCK_JUMP_S = 60.0  # a gap in a camera stream this long is a clock jump (or a paused recording), said by name


def _segments(image_t, odom_t, poses, topics: Topics, s: Sampling, where: str = "bag") -> list[Segment]:
    image_t = np.sort(image_t)
    gaps = np.diff(image_t)
    camera_hz = 1e9 / float(np.median(gaps)) if len(gaps) and np.median(gaps) > 0 else TARGET_RATE_HZ
    rate = auto_rate(camera_hz) if s.rate_hz is None else s.rate_hz
    period = 1e9 / rate
    # Ticks run within each stretch of the stream, never across a gap: a frame stamped before the clock
    # was set (seconds after 1970, the rest years later) is a stretch of its own, not a span to tick over.
    jumps = np.flatnonzero(gaps > max(s.max_gap_s, 0.0) * 1e9) + 1
    for j in jumps:
        if gaps[j - 1] > CLOCK_JUMP_S * 1e9:
            log.warning("%s: the stream jumps %.0f s from %s to %s (a clock set while recording, or a pause): "
                        "the trajectories are cut there", where, gaps[j - 1] / 1e9, _clock(int(image_t[j - 1])),
                        _clock(int(image_t[j])))
    chosen = []
    for run in np.split(image_t, jumps):
        ticks = run[0] + np.round(np.arange(int((run[-1] - run[0]) // period) + 1) * period).astype(np.int64)
        near = _nearest(run, ticks)
        # the image nearest each tick, within half a camera period (a tick in a gap of the stream keeps none)
        ok = np.abs(run[near] - ticks) <= 0.5e9 / camera_hz + 1e6
        chosen.append(np.unique(run[near[ok]]))  # a frame is never kept twice
    chosen = np.concatenate(chosen)
    order = np.argsort(odom_t, kind="stable")
    odom_t, poses = odom_t[order], poses[order]
    j = _nearest(odom_t, chosen)
    keep = np.abs(odom_t[j] - chosen) <= s.max_odom_gap_s * 1e9
    t, pose = chosen[keep], poses[j[keep]]
    yaw = _wrap(pose[:, 2] + topics.angle_offset)
    cuts = [0]
    for i in range(1, len(t)):
        step = pose[i, :2] - pose[i - 1, :2]
        forward = step[0] * math.cos(yaw[i - 1]) + step[1] * math.sin(yaw[i - 1])
        if t[i] - t[i - 1] > s.max_gap_s * 1e9 or forward < s.min_forward_m:
            cuts.append(i)
    cuts.append(len(t))
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b - a >= s.min_frames:
            out.append(Segment(t[a:b], pose[a:b, :2].copy(), yaw[a:b].copy(), camera_hz, rate))
    return out


def decode_image(msg, msgtype: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage -> uint8 RGB (H, W, 3)."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None or min(bgr.shape[:2]) < 2:
            raise ValueError(f"undecodable compressed image (format {msg.format!r})")
        return bgr[:, :, ::-1]
    from nomad_jax.ros_images import image_to_array

    return image_to_array(msg)


def process_image(rgb: np.ndarray, topics: Topics) -> np.ndarray:
    import cv2

    if topics.crop:
        h, w = rgb.shape[:2]
        if w / h > topics.crop:
            cw = int(round(h * topics.crop))
            rgb = rgb[:, (w - cw) // 2:(w - cw) // 2 + cw]
        else:
            ch = int(round(w / topics.crop))
            rgb = rgb[(h - ch) // 2:(h - ch) // 2 + ch]
    if topics.resize:
        rgb = cv2.resize(rgb, (topics.resize[1], topics.resize[0]), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


def frame_jpeg(msg, msgtype: str, topics: Topics) -> bytes:
    """The JPEG an episode stores for one image message: a CompressedImage already in JPEG that needs
    no crop or resize is kept byte for byte; anything else is decoded, processed and encoded (quality 95)."""
    from nomad_jax.data.rlds import encode_jpeg

    keep = msgtype.endswith("CompressedImage") and "jpeg" in msg.format.lower() and not topics.crop
    if keep and topics.resize is None:
        return bytes(msg.data)
    rgb = decode_image(msg, msgtype)
    if keep and rgb.shape[:2] == tuple(topics.resize):
        return bytes(msg.data)
    return encode_jpeg(process_image(rgb, topics))


def segment_frames(path: str | Path, segments: list[Segment], topics: Topics,
                   skipped: dict[int, str] | None = None) -> Iterator[tuple[int, Segment, list[bytes]]]:
    """Pass 2: (index, segment, frames) for each planned segment, in order, its frames as the JPEG bytes an
    episode stores (`frame_jpeg`), one segment at a time. A segment with a frame that cannot be read (a
    zero-height image, a corrupt JPEG) is left out, its reason in `skipped[index]` naming the bag, the
    topic and the frame's time; the other segments are kept."""
    path = Path(path)
    skipped = {} if skipped is None else skipped
    wanted = {int(t): k for k, seg in enumerate(segments) for t in seg.stamps}
    frames: list[dict[int, bytes] | None] = [{} for _ in segments]
    done = 0

    def ready():
        nonlocal done
        while done < len(segments) and (frames[done] is None or len(frames[done]) == len(segments[done].stamps)):
            if frames[done] is not None:
                yield done, segments[done], [frames[done][int(s)] for s in segments[done].stamps]
            frames[done] = None
            done += 1

    with _reading(path) as reader:
        image = _connection(reader, path, topics.image_topics, IMAGE_TYPES, "image")
        for _, t, raw in reader.messages(connections=[image]):
            k = wanted.get(int(t))
            if k is None or frames[k] is None or int(t) in frames[k]:
                continue
            try:
                frames[k][int(t)] = _image(reader, path, image, raw, topics, jpeg=True, t=int(t))
            except BagError as e:
                skipped[k] = f"{e}: trajectory left out"
                frames[k] = None
            yield from ready()
    yield from ready()
    if done < len(segments):
        raise BagError(f"{path}: image topic {image.topic} changed between the two passes")


def _clock(ns: int) -> str:
    """A receive time (ns since the epoch) as UTC to the millisecond."""
    import datetime

    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.timezone.utc).isoformat(timespec="milliseconds")


def bag_images(path: str | Path, image_topic: str, every_s: float, topics: Topics | None = None) -> list[np.ndarray]:
    """Frames of one image topic, one per `every_s` seconds of receive time (a topological map's nodes)."""
    if not (math.isfinite(every_s) and every_s > 0):
        raise ValueError(f"--every-s must be a finite number of seconds > 0, got {every_s}")
    path = Path(path)
    topics = topics or Topics((image_topic,), ("-",), resize=None)
    out, next_t = [], None
    with _reading(path) as reader:
        image = _connection(reader, path, (image_topic,), IMAGE_TYPES, "image")
        for _, t, raw in reader.messages(connections=[image]):
            if next_t is None or t >= next_t:
                out.append(_image(reader, path, image, raw, topics, jpeg=False, t=int(t)))
                next_t = t + int(round(every_s * 1e9))
    if not out:
        raise BagError(f"{path}: image topic {image_topic} has no messages")
    return out
