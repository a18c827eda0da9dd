"""OpenVLA's image preprocessing, bit for bit, as plain functions (usable from a LeRobot processor step).

Per featurizer (DINOv2, then SigLIP) the reference runs torchvision on a PIL image:

    [letterbox: pad to square with int(255 * mean)] -> resize (PIL bicubic) -> centre crop
    -> float32 [0, 1] (uint8 / 255) -> (x - mean) / std in float32

and stacks the 3-channel results to [6, 224, 224]. `resize-naive` (openvla-7b, Emma-X) forces 224 x 224;
`letterbox` and `resize-crop` resize the short side to 224 and keep the aspect ratio. The resize must be
PIL's: a torch bicubic resize differs by up to 5/255 per pixel, enough to change the model's output.

LeRobot hands images over as float32 CHW tensors in [0, 1] (decoded uint8 / 255). They are turned back
into the original uint8 by rounding to the nearest level (`round(x * 255)`), which is exact for such
values; truncating would turn 254.99997 into 254.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image, ImageOps

from lerobot_emma.model.configuration import RESIZE_STRATEGIES, VISION_BACKBONES, FeaturizerSpec

ImageLike = Image.Image | np.ndarray | torch.Tensor


def to_uint8_hwc(image: ImageLike) -> np.ndarray:
    """uint8 HWC RGB numpy / PIL / uint8 or float [0, 1] CHW tensor -> uint8 [H, W, 3]."""
    if isinstance(image, Image.Image):
        return np.asarray(image.convert("RGB"))
    if isinstance(image, torch.Tensor):
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"a tensor image must be CHW with 3 channels, got shape {list(image.shape)}")
        # Contiguous HWC: PIL would copy a strided array element by element, several times slower.
        if image.dtype == torch.uint8:
            return image.permute(1, 2, 0).contiguous().cpu().numpy()
        if image.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"a tensor image must be uint8, float32 or float64, got {image.dtype}")
        return np.ascontiguousarray(float_to_uint8(image.detach().cpu().numpy()).transpose(1, 2, 0))
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(
                f"a numpy image must be uint8 HWC with 3 channels, got {image.dtype} {image.shape}"
            )
        return image
    raise ValueError(f"unsupported image type {type(image).__name__}")


def float_to_uint8(values: np.ndarray) -> np.ndarray:
    """[0, 1] floats -> the uint8 levels they came from (nearest level).

    In the input's own precision: in float32, a level k / 255 times 255 is off k by at most about 3e-5
    (k * 2**-23), far from the 0.5 that would change the rounding. A NaN fails the range check (it
    compares false)."""
    if values.size and not (values.min() >= 0.0 and values.max() <= 1.0):
        raise ValueError(
            f"float images must lie in [0, 1], got range [{np.nanmin(values)}, {np.nanmax(values)}]"
        )
    return np.rint(values * values.dtype.type(255)).astype(np.uint8)


def _resize_short_side(image: Image.Image, size: int) -> Image.Image:
    """torchvision's `resize(img, size: int)`: short side to `size`, long side int(size * long / short)."""
    width, height = image.size
    short, long = min(width, height), max(width, height)
    new_short, new_long = size, int(size * long / short)
    new_size = (new_short, new_long) if width <= height else (new_long, new_short)
    return image if new_size == image.size else image.resize(new_size, Image.BICUBIC)


def _center_crop(image: Image.Image, size: int) -> Image.Image:
    """torchvision's `center_crop` for an image at least `size` on both sides."""
    width, height = image.size
    top, left = round((height - size) / 2.0), round((width - size) / 2.0)
    return image.crop((left, top, left + size, top + size))


def _letterbox(image: Image.Image, fill: tuple[int, int, int]) -> Image.Image:
    """Prismatic's letterbox: a symmetric border of int((max - side) / 2) on each side (an odd remainder
    stays unpadded)."""
    width, height = image.size
    side = max(width, height)
    horizontal, vertical = int((side - width) / 2), int((side - height) / 2)
    return ImageOps.expand(image, border=(horizontal, vertical, horizontal, vertical), fill=fill)


def _resized(image: Image.Image, spec: FeaturizerSpec, strategy: str) -> Image.Image:
    """One featurizer's geometry: PIL RGB image -> its S x S input image."""
    size = spec.image_size
    if strategy == "resize-naive":
        return image if image.size == (size, size) else image.resize((size, size), Image.BICUBIC)
    if strategy == "letterbox":
        image = _letterbox(image, tuple(int(255 * m) for m in spec.mean))
    return _center_crop(_resize_short_side(image, size), size)


def _normalised(image: Image.Image, spec: FeaturizerSpec) -> np.ndarray:
    """S x S PIL image -> float32 [3, S, S] in the featurizer's normalisation."""
    pixels = np.asarray(image, dtype=np.uint8).astype(np.float32) / np.float32(255)  # [S, S, 3]
    mean, std = np.asarray(spec.mean, np.float32), np.asarray(spec.std, np.float32)
    return ((pixels - mean) / std).transpose(2, 0, 1)


def _geometry_key(spec: FeaturizerSpec, strategy: str) -> tuple:
    """Featurizers with equal keys get the same resized image (DINOv2 and SigLIP at 224 px, unless
    letterboxed with their different fill colours), so it is computed once."""
    return spec.image_size, strategy, spec.mean if strategy == "letterbox" else None


def preprocess_image(
    image: ImageLike,
    vision_backbone_id: str = "dinosiglip-vit-so-224px",
    image_resize_strategy: str = "resize-naive",
) -> torch.Tensor:
    """One image -> pixel_values [3 * n_featurizers, S, S] float32 ([6, 224, 224] for the fused backbone)."""
    if vision_backbone_id not in VISION_BACKBONES:
        raise ValueError(
            f"unknown vision_backbone_id {vision_backbone_id!r}; known: {sorted(VISION_BACKBONES)}"
        )
    if image_resize_strategy not in RESIZE_STRATEGIES:
        raise ValueError(
            f"image_resize_strategy must be one of {RESIZE_STRATEGIES}, got {image_resize_strategy!r}"
        )
    pil = Image.fromarray(to_uint8_hwc(image))
    if min(pil.size) == 0:
        raise ValueError(f"empty image of size {pil.size}")
    resized: dict[tuple, Image.Image] = {}
    channels = []
    for spec in VISION_BACKBONES[vision_backbone_id]:
        key = _geometry_key(spec, image_resize_strategy)
        if key not in resized:
            resized[key] = _resized(pil, spec, image_resize_strategy)
        channels.append(_normalised(resized[key], spec))
    return torch.from_numpy(np.concatenate(channels))


def preprocess_images(
    images: Sequence[ImageLike] | torch.Tensor,
    vision_backbone_id: str = "dinosiglip-vit-so-224px",
    image_resize_strategy: str = "resize-naive",
) -> torch.Tensor:
    """A batch (a list, or a [B, 3, H, W] tensor as LeRobot batches it) -> [B, 3 * n_featurizers, S, S]."""
    if isinstance(images, torch.Tensor) and images.ndim != 4:
        raise ValueError(f"a batch tensor must be [B, 3, H, W], got shape {list(images.shape)}")
    return torch.stack([preprocess_image(i, vision_backbone_id, image_resize_strategy) for i in images])
