"""Hierarchical trajectory labels (numpy + hdbscan): segments, look-ahead targets, motion plans, and
ECoT's per-frame values (`labels.ecot`: move primitives, plan, gripper track, boxes)."""

from lerobot_emma.labels.ecot import move_primitives
from lerobot_emma.labels.gripper import binarize_gripper
from lerobot_emma.labels.motion import MotionPlan, describe_motions, motion_vectors, parse_motion_plan
from lerobot_emma.labels.segmentation import (
    PRESETS,
    SegmentationConfig,
    lookahead_indices,
    segment_timeline,
    segment_trajectory,
    segmentation_preset,
)
from lerobot_emma.labels.trajectory import (
    LabelConfig,
    LabelResult,
    TrajectoryLabels,
    iter_label_trajectories,
    label_trajectories,
    label_trajectory,
)

__all__ = [
    "PRESETS",
    "LabelConfig",
    "LabelResult",
    "MotionPlan",
    "SegmentationConfig",
    "TrajectoryLabels",
    "binarize_gripper",
    "describe_motions",
    "iter_label_trajectories",
    "label_trajectories",
    "label_trajectory",
    "lookahead_indices",
    "motion_vectors",
    "move_primitives",
    "parse_motion_plan",
    "segment_timeline",
    "segment_trajectory",
    "segmentation_preset",
]
