"""Image helpers shared by the stages that produce frames (readers, simulator envs, the builder)."""

from __future__ import annotations

import numpy as np
from PIL import Image


def squash(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (H, W, 3) frame without keeping the aspect ratio (PIL LANCZOS), as Bridge squashed its
    640x480 camera frames to 256x256."""
    if frame.shape[:2] == (height, width):
        return frame
    return np.asarray(Image.fromarray(frame).resize((width, height), Image.LANCZOS))
