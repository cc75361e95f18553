"""The ROS 2 node without ROS: camera messages of every encoding a robot publishes, its command line and
defaults, and `--check`, which loads and builds everything and prints what the node would run with."""

import io
import re
import subprocess
import sys
import types

import numpy as np
import pytest
from PIL import Image

from nomad_jax.ros_images import UnsupportedEncoding, compressed_to_array, image_to_array
from nomad_jax.runtime import ros2_node


def known_image(h: int = 6, w: int = 8) -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.integers(0, 256, (h, w, 3), np.uint8)


def image_msg(pixels: np.ndarray, encoding: str, pad: int = 0):
    """A sensor_msgs/Image stand-in: rows `pad` bytes longer than the pixels (as some drivers align them)."""
    h, w = pixels.shape[:2]
    rows = pixels.reshape(h, -1)
    data = np.concatenate([rows, np.full((h, pad), 7, np.uint8)], axis=1)
    return types.SimpleNamespace(height=h, width=w, encoding=encoding, step=data.shape[1], is_bigendian=0,
                                 data=data.tobytes())


@pytest.mark.parametrize("pad", [0, 5])
def test_every_camera_encoding_becomes_the_same_rgb_image(pad):
    rgb = known_image()
    rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 200, np.uint8)], axis=2)
    cases = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "rgba8": rgba, "bgra8": rgba[:, :, [2, 1, 0, 3]],
             "8UC3": rgb[:, :, ::-1]}
    for encoding, pixels in cases.items():
        out = image_to_array(image_msg(np.ascontiguousarray(pixels), encoding, pad))
        assert out.dtype == np.uint8 and out.flags.c_contiguous
        np.testing.assert_array_equal(out, rgb, err_msg=encoding)
    gray = rgb[:, :, 0]
    np.testing.assert_array_equal(image_to_array(image_msg(gray[:, :, None], "mono8", pad)),
                                  np.repeat(gray[:, :, None], 3, axis=2))


def test_yuv422_frames_match_opencvs_conversion():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(4)
    for encoding, code in (("yuv422", cv2.COLOR_YUV2RGB_UYVY), ("yuv422_yuy2", cv2.COLOR_YUV2RGB_YUYV)):
        packed = rng.integers(16, 236, (6, 16), np.uint8)  # 8 pixels a row, 2 bytes each
        want = cv2.cvtColor(packed.reshape(6, 8, 2), code)
        got = image_to_array(image_msg(packed.reshape(6, 8, 2), encoding))
        assert got.shape == (6, 8, 3)
        assert np.abs(got.astype(int) - want.astype(int)).max() <= 2, encoding


def test_compressed_frames_decode_and_bad_ones_are_named():
    yy, xx = np.mgrid[0:24, 0:32]
    rgb = np.stack([xx * 7, yy * 9, 255 - xx * 4], -1).astype(np.uint8)  # smooth: JPEG keeps it close
    png, jpg = io.BytesIO(), io.BytesIO()
    Image.fromarray(rgb).save(png, "PNG")
    Image.fromarray(rgb).save(jpg, "JPEG", quality=95)
    msg = lambda data, fmt: types.SimpleNamespace(format=fmt, data=np.frombuffer(data, np.uint8))  # noqa: E731
    np.testing.assert_array_equal(compressed_to_array(msg(png.getvalue(), "png")), rgb)
    assert np.abs(compressed_to_array(msg(jpg.getvalue(), "rgb8; jpeg compressed bgr8")).astype(int)
                  - rgb.astype(int)).mean() < 3
    with pytest.raises(ValueError, match="compressed camera frame .'jpeg', 10 bytes. cannot be decoded"):
        compressed_to_array(msg(jpg.getvalue()[:10], "jpeg"))
    bmp = io.BytesIO()
    Image.fromarray(rgb).save(bmp, "BMP")
    with pytest.raises(UnsupportedEncoding, match="compressed camera format 'BMP'"):
        compressed_to_array(msg(bmp.getvalue(), "bmp"))


def test_an_unknown_encoding_is_refused_by_name_and_a_short_frame_is_not_reshaped():
    with pytest.raises(UnsupportedEncoding, match="camera encoding 'bayer_rggb8' is not one the runtime reads"):
        image_to_array(image_msg(known_image()[:, :, :1], "bayer_rggb8"))
    short = image_msg(known_image(), "rgb8")
    short.data = short.data[:-10]
    with pytest.raises(ValueError, match="camera frame 8x6 rgb8: 134 bytes with rows of 24 bytes"):
        image_to_array(short)
    with pytest.raises(ValueError, match="0x6 pixels"):
        image_to_array(types.SimpleNamespace(height=6, width=0, encoding="rgb8", step=0, data=b""))


def test_help_shows_every_default_and_topics_come_from_one_place(capsys):
    with pytest.raises(SystemExit):
        ros2_node.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    defaults = ros2_node.Topics()
    assert defaults.cmd_vel == "/cmd_vel"
    for flag, value in (("--image-topic", defaults.image), ("--cmd-vel-topic", defaults.cmd_vel),
                        ("--waypoint-topic", defaults.waypoint), ("--reached-topic", defaults.reached),
                        ("--odom-topic", "none"), ("--mode", "explore"), ("--seed", "0")):
        assert flag in text and f"(default: {value})" in text, flag
    args = ros2_node.parse_args(["--checkpoint", "x", "--image-topic", "/cam/image_raw/compressed"])
    t = ros2_node.topics_of(args)
    assert t.transport() == "compressed" and t.transport("raw") == "raw" and ros2_node.Topics().transport() == "raw"


def test_check_prints_what_the_node_runs_with_and_refuses_in_one_line(tiny_onnx, tmp_path):
    """`--check` with no rclpy in the process: the export, topics, rate, limits and deployment."""
    run = lambda *a: subprocess.run([sys.executable, "-m", "nomad_jax.runtime.ros2_node", *a],  # noqa: E731
                                    capture_output=True, text=True, cwd=tmp_path)
    r = run("--checkpoint", str(tiny_onnx), "--check", "--max-v", "0.3", "--image-topic", "/cam/compressed",
            "--cmd-vel-topic", "/base/cmd_vel")
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert "onnxruntime_" in out and "explore (goal hidden)" in out
    assert "subscribes: /cam/compressed (sensor_msgs/CompressedImage)" in out
    assert "publishes: /base/cmd_vel (geometry_msgs/Twist), /waypoint" in out
    assert "rate: 4 Hz; limits: max_v 0.3 m/s, max_w 1.2 rad/s" in out and "radius=3" in out
    for args, message in (((str(tmp_path / "nowhere"),), "nowhere: no such directory"),
                          ((str(tiny_onnx), "--recovery", "on"), "--recovery on needs --odom-topic"),
                          ((str(tiny_onnx), "--goal", str(tmp_path / "goal.png")), "--goal .*goal.png: not an image file")):
        r = run("--checkpoint", args[0], *args[1:], "--check")
        assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert re.search(message, r.stderr), r.stderr
