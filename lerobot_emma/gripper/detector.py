"""Gripper detection in camera frames: OWLv2 finds the gripper box from a text query, SAM segments it.

ECoT's recipe (OWL-ViT + SAM, then a state->pixel fit) with OWLv2, the better open-vocabulary detector in
transformers. The pixel is taken from the SAM mask by `pixel_rule` (`pixel_rule.py`: ECoT's bottom-right
point by default, or the centroid, which falls back to the box centre for an empty mask); without SAM it
is the box centre. Frames whose best box scores under the threshold are NaN, for the track to fill.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from transformers import Owlv2ForObjectDetection, Owlv2Processor, SamModel, SamProcessor

from lerobot_emma.gripper.pixel_rule import PIXEL_RULES, mask_pixel

DEFAULT_QUERY = "the black robotic gripper"
DEFAULT_OWL = "google/owlv2-base-patch16-ensemble"
DEFAULT_SAM = "facebook/sam-vit-base"


@dataclass(frozen=True)
class Detections:
    """Per-frame detections; coordinates are fractions of image width/height, NaN where nothing was found."""

    pixels: np.ndarray  # (T, 2) float32 (x, y)
    boxes: np.ndarray  # (T, 4) float32 (x0, y0, x1, y1)
    scores: np.ndarray  # (T,) float32 best box score, kept also where under the threshold

    @property
    def detected(self) -> np.ndarray:
        return np.isfinite(self.pixels).all(axis=1)


class GripperDetector(Protocol):
    """Anything that turns (T, H, W, 3) uint8 frames into `Detections`."""

    def detect(self, frames: np.ndarray) -> Detections: ...


class OwlSamDetector:
    """OWLv2 text-queried box, optionally refined to a pixel of its SAM mask; batched over frames."""

    def __init__(
        self,
        owl_model: Owlv2ForObjectDetection,
        owl_processor: Owlv2Processor,
        sam_model: SamModel | None = None,
        sam_processor: SamProcessor | None = None,
        query: str = DEFAULT_QUERY,
        score_threshold: float = 0.1,
        batch_size: int = 8,
        device: str = "cpu",
        pixel_rule: str = "ecot",
    ) -> None:
        if (sam_model is None) != (sam_processor is None):
            raise ValueError("give both sam_model and sam_processor, or neither")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if pixel_rule not in PIXEL_RULES:
            raise ValueError(f"pixel_rule must be one of {PIXEL_RULES}, got {pixel_rule!r}")
        self.pixel_rule = pixel_rule
        self.owl_model, self.owl_processor = owl_model.to(device).eval(), owl_processor
        self.sam_model = None if sam_model is None else sam_model.to(device).eval()
        self.sam_processor = sam_processor
        self.query, self.score_threshold, self.batch_size, self.device = (
            query,
            score_threshold,
            batch_size,
            device,
        )

    @classmethod
    def from_pretrained(
        cls,
        owl_model: str = DEFAULT_OWL,
        sam_model: str | None = DEFAULT_SAM,
        **kwargs,
    ) -> OwlSamDetector:
        """Load from Hub ids or local folders (`sam_model=None`: no SAM); OSError if unavailable."""
        owl = Owlv2ForObjectDetection.from_pretrained(owl_model)
        owl_processor = Owlv2Processor.from_pretrained(owl_model)
        if sam_model is None:
            return cls(owl, owl_processor, **kwargs)
        return cls(
            owl,
            owl_processor,
            SamModel.from_pretrained(sam_model),
            SamProcessor.from_pretrained(sam_model),
            **kwargs,
        )

    @torch.inference_mode()
    def detect(self, frames: np.ndarray) -> Detections:
        """Detect the gripper in (T, H, W, 3) uint8 frames of one camera."""
        parts = self._in_batches(frames, self._detect_batch)
        if not parts:
            empty = np.zeros((0, 2), np.float32)
            return Detections(empty, np.zeros((0, 4), np.float32), np.zeros(0, np.float32))
        pixels, boxes, scores = (np.concatenate(column) for column in zip(*parts, strict=True))
        return Detections(pixels, boxes, scores)

    def _in_batches(self, frames: np.ndarray, run: Callable[[np.ndarray], tuple]) -> list[tuple]:
        """`run` on consecutive batches of `batch_size` frames of (T, H, W, 3) `frames`."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"expected frames (T, H, W, 3), got {frames.shape}")
        return [run(frames[i : i + self.batch_size]) for i in range(0, len(frames), self.batch_size)]

    def _detect_batch(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        boxes, scores = (column[:, 0] for column in self._owl_boxes(frames, (self.query,)))
        found = scores >= self.score_threshold
        boxes[~found] = np.nan
        pixels = np.column_stack([boxes[:, 0] + boxes[:, 2], boxes[:, 1] + boxes[:, 3]]) / 2
        if self.sam_model is not None and found.any():
            from_masks = self._mask_pixels(frames[found], boxes[found])
            pixels[found] = np.where(np.isfinite(from_masks), from_masks, pixels[found])
        return pixels.astype(np.float32), boxes.astype(np.float32), scores.astype(np.float32)

    @torch.inference_mode()
    def best_boxes(self, frames: np.ndarray, queries: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Per frame and text query, the top-scoring OWLv2 box as fractions of the frame, (T, Q, 4)
        float32 (x0, y0, x1, y1), and its sigmoid score, (T, Q); no threshold. Batched over frames, each
        frame's image embedding shared by the queries."""
        if not queries:
            raise ValueError("give at least one query")
        parts = self._in_batches(frames, lambda batch: self._owl_boxes(batch, tuple(queries)))
        if not parts:
            return np.zeros((0, len(queries), 4), np.float32), np.zeros((0, len(queries)), np.float32)
        boxes, scores = (np.concatenate(column).astype(np.float32) for column in zip(*parts, strict=True))
        return boxes, scores

    def _owl_boxes(self, frames: np.ndarray, queries: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """One OWLv2 pass: the top box per frame and query, (B, Q, 4) fractions of the frame, and (B, Q)
        scores.

        OWLv2 pads each image at the bottom/right to a square before resizing, so its normalised boxes are
        relative to that square: scale by side / width and side / height to get fractions of the frame.
        """
        inputs = self.owl_processor(
            text=[list(queries)] * len(frames), images=list(frames), return_tensors="pt"
        ).to(self.device)
        outputs = self.owl_model(**inputs)
        logits = outputs.logits.float()  # (B, patches, Q)
        best = logits.argmax(dim=1)  # (B, Q)
        rows = torch.arange(len(frames), device=logits.device)[:, None]
        scores = torch.sigmoid(logits.gather(1, best[:, None, :])[:, 0]).cpu().numpy()  # (B, Q)
        centre_x, centre_y, width, height = np.moveaxis(
            outputs.pred_boxes[rows, best].float().cpu().numpy(), -1, 0
        )
        corners = np.stack(
            [centre_x - width / 2, centre_y - height / 2, centre_x + width / 2, centre_y + height / 2],
            axis=-1,
        )
        frame_h, frame_w = frames.shape[1:3]
        side = max(frame_h, frame_w)
        corners *= np.array([side / frame_w, side / frame_h, side / frame_w, side / frame_h])
        return np.clip(corners, 0.0, 1.0), scores

    def _mask_pixels(self, frames: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """The `pixel_rule` pixel (fractions) of the SAM mask of each frame prompted with its box (the
        centroid rule gives NaN for an empty mask, ECoT's a pixel up-left of the frame)."""
        frame_h, frame_w = frames.shape[1:3]
        box_px = boxes * np.array([frame_w, frame_h, frame_w, frame_h])
        inputs = self.sam_processor(
            images=list(frames), input_boxes=[[box.tolist()] for box in box_px], return_tensors="pt"
        ).to(self.device)
        outputs = self.sam_model(
            pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=False
        )
        masks = self.sam_processor.image_processor.post_process_masks(
            outputs.pred_masks.cpu(), inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu()
        )
        size = np.array([frame_w, frame_h], dtype=np.float64)
        return np.array([np.array(mask_pixel(mask[0, 0].numpy(), self.pixel_rule)) / size for mask in masks])
