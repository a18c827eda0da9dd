"""Image preprocessing equals OpenVLA's, bit for bit: an independent PIL + numpy recipe and torchvision."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from lerobot_emma.model.image_processing import float_to_uint8, preprocess_image, preprocess_images

DINO = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
SIGLIP = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))


def camera_frame(height: int = 480, width: int = 640, seed: int = 0) -> np.ndarray:
    """A non-square uint8 frame with both smooth gradients and noise (so resampling matters)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    smooth = np.stack([x * 255 / width, y * 255 / height, (x + y) * 127 / (width + height)], axis=-1)
    return np.clip(smooth + rng.normal(0, 25, smooth.shape), 0, 255).astype(np.uint8)


def documented_recipe(frame: np.ndarray) -> np.ndarray:
    """reference/openvla.md §6: PIL bicubic to 224 x 224, uint8 / 255 in float32, (x - mean) / std, stack."""
    resized = np.asarray(Image.fromarray(frame).resize((224, 224), Image.BICUBIC))
    unit = resized.astype(np.float32) / np.float32(255.0)
    parts = [(unit - np.float32(m)) / np.float32(s) for m, s in zip(*DINO, strict=True)]
    parts += [(unit - np.float32(m)) / np.float32(s) for m, s in zip(*SIGLIP, strict=True)]
    return np.stack([p[..., i % 3] for i, p in enumerate(parts)])  # [6, 224, 224]


def test_matches_the_documented_recipe_bit_for_bit():
    frame = camera_frame()
    out = preprocess_image(frame)
    assert out.shape == (6, 224, 224) and out.dtype == torch.float32
    np.testing.assert_array_equal(out.numpy(), documented_recipe(frame))


def test_every_input_kind_gives_the_same_pixels():
    frame = camera_frame(256, 256, seed=1)
    chw = torch.from_numpy(frame).permute(2, 0, 1)
    expected = preprocess_image(frame)
    for image in (
        Image.fromarray(frame),
        chw,
        chw.float() / 255,
        chw.double() / 255,
        Image.fromarray(frame).convert("RGBA"),
    ):
        assert torch.equal(preprocess_image(image), expected)


def test_float_images_round_back_to_their_uint8_levels():
    levels = np.arange(256, dtype=np.uint8)
    for dtype in (np.float32, np.float64):
        assert np.array_equal(float_to_uint8(levels.astype(dtype) / dtype(255)), levels)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        float_to_uint8(np.array([0.5, 1.01]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        float_to_uint8(np.array([0.5, np.nan], dtype=np.float32))


def test_matches_torchvision_as_the_reference_processor_calls_it():
    tvf = pytest.importorskip("torchvision.transforms.functional")
    frame = camera_frame(300, 500, seed=2)
    pil = Image.fromarray(frame)
    parts = []
    for mean, std in (DINO, SIGLIP):
        resized = tvf.resize(pil, (224, 224), interpolation=tvf.InterpolationMode.BICUBIC, antialias=True)
        cropped = tvf.center_crop(resized, (224, 224))
        parts.append(tvf.normalize(tvf.to_tensor(cropped), mean, std))
    assert torch.equal(preprocess_image(frame), torch.vstack(parts))


@pytest.mark.parametrize("size", [(300, 500), (501, 300), (224, 224)])
def test_letterbox_matches_torchvision(size):
    tvf = pytest.importorskip("torchvision.transforms.functional")
    frame = camera_frame(*size, seed=3)
    pil = Image.fromarray(frame)
    parts = []
    for mean, std in (DINO, SIGLIP):
        (w, h), side = pil.size, max(pil.size)
        pad = (int((side - w) / 2), int((side - h) / 2)) * 2
        padded = tvf.pad(pil, list(pad), fill=tuple(int(255 * m) for m in mean), padding_mode="constant")
        resized = tvf.resize(padded, 224, interpolation=tvf.InterpolationMode.BICUBIC, antialias=True)
        parts.append(tvf.normalize(tvf.to_tensor(tvf.center_crop(resized, (224, 224))), mean, std))
    assert torch.equal(preprocess_image(frame, image_resize_strategy="letterbox"), torch.vstack(parts))


def test_torch_bicubic_is_not_the_same_resize():
    """Why the PIL path matters: a tensor-backend bicubic resize gives different pixels."""
    frame = camera_frame()
    chw = torch.from_numpy(frame).permute(2, 0, 1)[None].float()
    torch_resized = torch.nn.functional.interpolate(chw, size=(224, 224), mode="bicubic", antialias=True)
    pil_resized = torch.from_numpy(np.array(Image.fromarray(frame).resize((224, 224), Image.BICUBIC)))
    assert (torch_resized[0].permute(1, 2, 0).round().clamp(0, 255) - pil_resized).abs().max() >= 1


def test_single_backbone_and_batches():
    frames = torch.from_numpy(np.stack([camera_frame(seed=i) for i in range(2)])).permute(0, 3, 1, 2) / 255
    siglip = preprocess_images(frames, "siglip-vit-so400m", "letterbox")
    assert siglip.shape == (2, 3, 224, 224)
    assert torch.equal(siglip[1], preprocess_image(frames[1], "siglip-vit-so400m", "letterbox"))
    assert torch.equal(preprocess_images(frames)[0, 3:], preprocess_image(frames[0])[3:])


def test_bad_images_are_refused():
    bad = [
        np.zeros((224, 224), np.uint8),  # grayscale
        np.zeros((224, 224, 3), np.float32),  # float HWC
        torch.zeros(224, 224, 3),  # HWC tensor
        torch.zeros(3, 224, 224, dtype=torch.bfloat16),
        torch.full((3, 8, 8), 2.0),  # not in [0, 1]
        [[0, 1]],
    ]
    for image in bad:
        with pytest.raises(ValueError):
            preprocess_image(image)
    with pytest.raises(ValueError, match="vision_backbone_id"):
        preprocess_image(camera_frame(), "clip-vit-l")
    with pytest.raises(ValueError, match="strategy"):
        preprocess_image(camera_frame(), image_resize_strategy="crop")
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        preprocess_images(torch.zeros(3, 8, 8))
