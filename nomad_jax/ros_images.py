"""ROS camera messages to the runtime's frames: uint8 (H, W, 3) RGB, whatever the camera publishes.

`sensor_msgs/Image` in rgb8, bgr8, rgba8, bgra8, mono8, yuv422 (UYVY) and yuv422_yuy2 (YUYV), rows
`step` bytes apart (padding dropped); `sensor_msgs/CompressedImage` in JPEG or PNG. Any other encoding
raises `UnsupportedEncoding` naming it. Duck-typed on the message fields, so it runs (and is tested)
without ROS. NumPy and Pillow only.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

# encoding -> (bytes per pixel, channel order of the bytes); yuv formats pack 2 pixels in 4 bytes
CHANNELS = {"rgb8": (3, "RGB"), "bgr8": (3, "BGR"), "rgba8": (4, "RGBA"), "bgra8": (4, "BGRA"),
            "mono8": (1, "L"), "8UC1": (1, "L"), "8UC3": (3, "BGR"),  # OpenCV's bridge: 8UC3 is BGR
            "yuv422": (2, "UYVY"), "uyvy": (2, "UYVY"), "yuv422_yuy2": (2, "YUYV"), "yuyv": (2, "YUYV")}
ENCODINGS = tuple(CHANNELS)
MAX_PIXELS = 64_000_000  # a frame larger than this (8K is 33 M) is refused, not decoded


class UnsupportedEncoding(ValueError):
    """A camera encoding the runtime cannot read: refused once, by name, not frame after frame."""


def _bytes(data) -> np.ndarray:
    try:
        return np.frombuffer(data, np.uint8)
    except TypeError:  # a list of ints
        return np.asarray(data, np.uint8)


def _yuv422_to_rgb(packed: np.ndarray, order: str) -> np.ndarray:
    """(H, 2W) bytes of 4:2:2 (UYVY or YUYV) -> (H, W, 3) RGB, BT.601 limited range (OpenCV's rule)."""
    if order == "UYVY":
        u, y, v = packed[:, 0::4], packed[:, 1::2], packed[:, 2::4]
    else:
        y, u, v = packed[:, 0::2], packed[:, 1::4], packed[:, 3::4]
    y = (y.astype(np.float32) - 16.0) * 1.164
    u = np.repeat(u.astype(np.float32) - 128.0, 2, axis=1)
    v = np.repeat(v.astype(np.float32) - 128.0, 2, axis=1)
    rgb = np.stack([y + 1.596 * v, y - 0.391 * u - 0.813 * v, y + 2.018 * u], axis=-1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image -> uint8 (H, W, 3) RGB (a copy, free of the message's buffer)."""
    encoding = str(msg.encoding)
    if encoding not in CHANNELS:
        raise UnsupportedEncoding(f"camera encoding {encoding!r} is not one the runtime reads "
                                  f"({', '.join(ENCODINGS)}); republish the topic in rgb8 or as CompressedImage")
    per_pixel, order = CHANNELS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h < 2 or w < 2 or h * w > MAX_PIXELS or (order in ("UYVY", "YUYV") and w % 2):
        raise ValueError(f"camera frame of {w}x{h} pixels ({encoding}) cannot be a camera view")
    data = _bytes(msg.data)
    if step < w * per_pixel or len(data) < h * step:
        raise ValueError(f"camera frame {w}x{h} {encoding}: {len(data)} bytes with rows of {step} bytes, "
                         f"expected at least {h} rows of {w * per_pixel}")
    rows = data[:h * step].reshape(h, step)[:, :w * per_pixel]
    if order in ("UYVY", "YUYV"):
        return _yuv422_to_rgb(rows, order)
    px = rows.reshape(h, w, per_pixel)
    if order == "L":
        return np.repeat(px, 3, axis=2)
    return np.ascontiguousarray(px[:, :, [2, 1, 0]] if order.startswith("BGR") else px[:, :, :3])


def compressed_to_array(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG or PNG, whatever `format` says) -> uint8 (H, W, 3) RGB."""
    data = bytes(_bytes(msg.data))
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format not in ("JPEG", "PNG"):
                raise UnsupportedEncoding(f"compressed camera format {im.format!r} ({msg.format!r}) is not JPEG or PNG")
            if im.width * im.height > MAX_PIXELS:
                raise ValueError(f"compressed camera frame of {im.width}x{im.height} pixels cannot be a camera view")
            return np.asarray(im.convert("RGB"))
    except (OSError, Image.DecompressionBombError) as e:  # truncated or not an image
        raise ValueError(f"compressed camera frame ({msg.format!r}, {len(data)} bytes) cannot be decoded: {e}") from None
