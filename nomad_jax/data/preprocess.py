"""The one image preprocessing function, shared by the training pipeline, the evaluators and the robot.

Reference `resize_and_aspect_crop`: centre-crop to 4:3 (torchvision `center_crop` rounding, zero padding
when the crop is larger than the frame), then PIL's default BICUBIC (antialiased) resize to the model size,
then [0, 1]. PIL is used so the pixels are the reference's. NumPy + Pillow only: no TensorFlow, no JAX.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

ASPECT_RATIO = 4 / 3
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _center_crop(img: Image.Image, crop_h: int, crop_w: int) -> Image.Image:
    """torchvision.transforms.functional.center_crop on a PIL image (zero-pads a too-large crop)."""
    w, h = img.size
    if crop_w > w or crop_h > h:
        left, top = max(crop_w - w, 0) // 2, max(crop_h - h, 0) // 2
        right, bottom = (max(crop_w - w, 0) + 1) // 2, (max(crop_h - h, 0) + 1) // 2
        canvas = Image.new(img.mode, (w + left + right, h + top + bottom), 0)
        canvas.paste(img, (left, top))
        img, (w, h) = canvas, canvas.size
        if (crop_w, crop_h) == (w, h):
            return img
    top, left = int(round((h - crop_h) / 2.0)), int(round((w - crop_w) / 2.0))
    return img.crop((left, top, left + crop_w, top + crop_h))


def crop_and_resize(frame: np.ndarray, size: tuple[int, int] = (96, 96)) -> np.ndarray:
    """uint8 (H0, W0, 3) RGB frame -> uint8 (size[0], size[1], 3): 4:3 centre crop, then bicubic resize.

    `size` is (height, width).
    """
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected a uint8 (H, W, 3) RGB frame, got {frame.dtype} {frame.shape}")
    img = Image.fromarray(frame)
    w, h = img.size
    if w > h:
        img = _center_crop(img, h, int(h * ASPECT_RATIO))
    else:
        img = _center_crop(img, int(w / ASPECT_RATIO), w)
    return np.asarray(img.resize((size[1], size[0]), Image.BICUBIC))


def preprocess_image(frame_uint8_hwc: np.ndarray, size: tuple[int, int] = (96, 96)) -> np.ndarray:
    """uint8 (H0, W0, 3) -> float32 (size[0], size[1], 3) in [0, 1] (what the reference's to_tensor gives)."""
    return crop_and_resize(frame_uint8_hwc, size).astype(np.float32) / 255.0


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG (or PNG) bytes -> uint8 (H, W, 3) RGB, decoded by PIL as the reference does."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as e:  # PIL raises several types for corrupt data
        raise ValueError(f"cannot decode image ({len(data)} bytes): {e}") from e


def imagenet_normalize(x):
    """[0, 1] (..., 3) -> ImageNet-normalised; NumPy or jax arrays. The model's input convention."""
    return (x - IMAGENET_MEAN) / IMAGENET_STD


def to_model_input(images_uint8):
    """uint8 crop-and-resized images -> the model's float input; NumPy or jax arrays (runs on device in
    training so batches travel as uint8)."""
    return imagenet_normalize(images_uint8 / 255.0)
