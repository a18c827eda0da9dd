"""The camera image as the released checkpoints' own evaluation scripts hand it to the processor.

Each evaluation resizes the camera frame before OpenVLA's processor (`image_processing.py`) sees it, and
a checkpoint is evaluated fairly only through the same path (read from the authors' scripts):

- `openvla_simpler`: SimplerEnv's OpenVLA policy, `cv2.resize(image, (224, 224), INTER_AREA)`.
- `openvla_robot`: OpenVLA's Bridge robot script (`experiments/robot/bridge`): a JPEG encode/decode,
  as the RLDS builder stored the frames, then a Lanczos-3 antialiased resize to 224.
- `emma_x_robot`: Emma-X's robot loop: that path to 256 (the image its gripper detector reads), and the
  same path again from there to 224 for the model.
- `openvla_libero`: OpenVLA's LIBERO script: the Bridge path, then, because the LIBERO fine-tunes were
  trained with random crops, the centre crop of area 0.9 (side sqrt(0.9)) resized back to 224 (bilinear).
  LIBERO's 180-degree turn is LeRobot's LIBERO processor's job, not this one's.

The authors resize with TensorFlow (quality-95 JPEG, `tf.image.resize(..., "lanczos3", antialias=True)`,
`tf.image.crop_and_resize`); here the same operations are Pillow's, whose kernels differ from TF's by
about a grey level at edges. It is the path, not its rounding, that a checkpoint is sensitive to.
"""

from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image

EVAL_IMAGE_TRANSFORMS = ("none", "openvla_simpler", "openvla_robot", "emma_x_robot", "openvla_libero")
MODEL_SIZE = 224
EMMA_X_DETECTOR_SIZE = 256
JPEG_QUALITY = 95  # tf.image.encode_jpeg's default
LIBERO_CROP_AREA = 0.9


def _jpeg_round_trip(image: Image.Image) -> Image.Image:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=JPEG_QUALITY)
    buffer.seek(0)
    return Image.open(buffer).convert("RGB")


def _robot_resize(image: Image.Image, size: int) -> Image.Image:
    """OpenVLA's `resize_image`: JPEG round trip, then an antialiased Lanczos resize to size x size."""
    return _jpeg_round_trip(image).resize((size, size), Image.LANCZOS)


def _centre_crop(image: Image.Image, area: float) -> Image.Image:
    """OpenVLA's `crop_and_resize`: the centre crop of `area` of the image, back to the image's size."""
    width, height = image.size
    side = math.sqrt(area)
    box = ((1 - side) / 2 * width, (1 - side) / 2 * height, (1 + side) / 2 * width, (1 + side) / 2 * height)
    return image.resize((MODEL_SIZE, MODEL_SIZE), Image.BILINEAR, box=box)


def eval_image(image: np.ndarray, transform: str) -> np.ndarray:
    """A uint8 HWC camera frame -> the uint8 HWC image the named evaluation gives its processor."""
    if transform not in EVAL_IMAGE_TRANSFORMS:
        raise ValueError(f"image_transform must be one of {EVAL_IMAGE_TRANSFORMS}, got {transform!r}")
    if transform == "none":
        return image
    if transform == "openvla_simpler":
        import cv2  # opencv ships with LeRobot; needed only here

        return cv2.resize(image, (MODEL_SIZE, MODEL_SIZE), interpolation=cv2.INTER_AREA)
    pil = Image.fromarray(image)
    if transform == "emma_x_robot":
        pil = _robot_resize(pil, EMMA_X_DETECTOR_SIZE)
    pil = _robot_resize(pil, MODEL_SIZE)
    if transform == "openvla_libero":
        pil = _centre_crop(pil, LIBERO_CROP_AREA)
    return np.asarray(pil)
