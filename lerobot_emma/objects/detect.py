"""Per-frame boxes of the objects an instruction names, for ECoT's VISIBLE OBJECTS.

ECoT (`../shared/reference/ecot.md` §4.1) captions each episode's first `image_0` with a VLM and grounds the
caption's phrases with Grounding DINO (box threshold 0.3, boxes on the 256 x 256 frame). Here the phrases are
the instruction's own manipulated object and target (`annotate.task_objects`: "put the red spoon into the
pot" -> "red spoon", "pot"), each detected in every frame by the OWLv2 the gripper locator uses, one box per
phrase: its top-scoring box where that scores at least `score_threshold`, else none (NaN). A frame without
any box gets ECoT's empty VISIBLE OBJECTS. Simulator recordings need none of this: their boxes are exact,
projected from the object poses (`Episode.object_boxes`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_emma.annotate import task_objects
from lerobot_emma.gripper.detector import DEFAULT_OWL, OwlSamDetector

METHODS = ("none", "owlv2")
GENERIC = "object"  # what `task_objects` answers when the instruction names nothing: not a phrase to detect


@dataclass
class ObjectDetectorConfig:
    """How the builder finds the boxes of VISIBLE OBJECTS in episodes whose source has none."""

    # "none": no detection (VISIBLE OBJECTS stays ECoT's "" unless the source has boxes); "owlv2": detect
    # the instruction's object and target phrases in every frame of the first camera.
    method: str = "none"
    owl_model: str = DEFAULT_OWL  # Hub id or local folder
    # OWLv2 sigmoid score under which a phrase counts as not visible in a frame (ECoT's Grounding DINO box
    # threshold is 0.3; OWLv2's scores run lower, see the gripper locator's 0.1).
    score_threshold: float = 0.1
    batch_size: int = 8  # frames per OWLv2 forward pass
    device: str = "cpu"  # torch device, e.g. "cuda"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")


def load_object_detector(config: ObjectDetectorConfig) -> OwlSamDetector:
    """OWLv2 alone (no SAM: boxes are all ECoT writes); OSError when its weights are not available."""
    return OwlSamDetector.from_pretrained(
        config.owl_model, None, batch_size=config.batch_size, device=config.device
    )


def object_phrases(instruction: str) -> tuple[str, ...]:
    """The instruction's manipulated object, then its target when it has one; () when it names neither."""
    objects = task_objects(instruction)
    phrases = (objects.object, objects.target)
    return tuple(dict.fromkeys(p for p in phrases if p and p != GENERIC))


def detect_objects(
    frames: np.ndarray, phrases: tuple[str, ...], detector: OwlSamDetector, score_threshold: float
) -> dict[str, np.ndarray]:
    """Phrase -> (T, 4) boxes (x0, y0, x1, y1) as fractions of the frame, NaN where under the threshold."""
    if not phrases:
        return {}
    boxes, scores = detector.best_boxes(frames, phrases)
    boxes[scores < score_threshold] = np.nan
    return {phrase: boxes[:, k] for k, phrase in enumerate(phrases)}
