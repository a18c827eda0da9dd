"""One Episode + its labels -> the per-frame dicts LeRobot's `add_frame` takes, with the Emma columns."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lerobot_emma import schema
from lerobot_emma.episode import Episode
from lerobot_emma.labels import TrajectoryLabels, binarize_gripper, ecot
from lerobot_emma.utils.images import squash

# Written only for episodes that carry phases (`Episode.phases`, e.g. scripted-expert rollouts), so
# BridgeV2 datasets keep exactly the schema's columns.
PHASE = "provenance.phase"
PHASE_FEATURE = {"dtype": "string", "shape": (1,), "names": None}


@dataclass(frozen=True)
class SegmentText:
    """The annotation: per segment (subtask, reason) and, when asked, ECoT's move reason per frame; the
    annotation stage fills it, empty until then."""

    subtasks: tuple[str, ...] = ()
    reasons: tuple[str, ...] = ()
    move_reasons: tuple[str, ...] = ()


def relabel_actions(episode: Episode) -> Episode:
    """OpenVLA's `bridge_orig` action relabelling: movement = state[t+1] - state[t] (angles wrapped),
    gripper binarised with Bridge's rule; the last frame has no next state and is dropped."""
    if len(episode) < 2:
        raise ValueError(f"relabelled actions need at least 2 frames, episode has {len(episode)}")
    movement = np.diff(episode.states[:, :6], axis=0)
    movement[:, 3:] = (movement[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    gripper = binarize_gripper(episode.actions[:-1, 6])
    actions = np.column_stack([movement, gripper]).astype(np.float32)
    return replace(episode.take(slice(0, -1)), actions=actions)


def extra_features(episode: Episode) -> dict[str, dict]:
    """Columns beyond `schema.dataset_features` that this episode's frames carry."""
    return {} if episode.phases is None else {PHASE: PHASE_FEATURE}


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """Square `squash` of every frame, as Bridge's own numpy/RLDS conversion squashed its images."""
    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([squash(f, size, size) for f in frames])


def camera_frames(
    episode: Episode, cameras: tuple[str, ...], image_size: int | None
) -> dict[str, np.ndarray]:
    """The requested cameras' frames; a camera the episode lacks (all black in Bridge) is an error."""
    missing = [name for name in cameras if name not in episode.images]
    if missing:
        raise ValueError(
            f"missing images: camera(s) {missing} absent or all black (has {sorted(episode.images)})"
        )
    return {
        name: episode.images[name] if image_size is None else resize_frames(episode.images[name], image_size)
        for name in cameras
    }


NAN_PX = np.full(2, np.nan, dtype=np.float32)


def episode_frames(
    episode: Episode,
    labels: TrajectoryLabels,
    images: dict[str, np.ndarray],
    text: SegmentText | None = None,
    gripper_px: np.ndarray | None = None,
) -> list[dict]:
    """Frame dicts for `LeRobotDataset.add_frame`; `gripper_px` (T, 2) in image fractions, NaN = unknown."""
    length = len(episode)
    text = text or SegmentText()
    if gripper_px is None:
        gripper_px = np.full((length, 2), np.nan, dtype=np.float32)
    subtasks = _per_frame(text.subtasks, labels, "subtasks")
    reasons = _per_frame(text.reasons, labels, "reasons")
    ecot_values = ecot_columns(episode, labels, text, gripper_px)
    frames = []
    for t in range(length):
        target = int(labels.lookahead[t])
        frame = {f"{schema.IMAGE_PREFIX}{name}": camera[t] for name, camera in images.items()}
        frame.update(
            {
                schema.STATE: episode.states[t].astype(np.float32),
                schema.ACTION: episode.actions[t].astype(np.float32),
                schema.SEGMENT_INDEX: np.array([labels.segment_ids[t]], dtype=np.int64),
                schema.LOOKAHEAD_INDEX: np.array([target], dtype=np.int64),
                schema.MOTION_PLAN: labels.motion_plans[t],
                schema.SUBTASK: subtasks[t],
                schema.REASON: reasons[t],
                schema.GRIPPER_PX: gripper_px[t].astype(np.float32),
                # a release's last segment looks at its last frame, which it has no sample for (not here)
                schema.LOOKAHEAD_GRIPPER_PX: gripper_px[target].astype(np.float32)
                if target < length
                else NAN_PX,
                **dict.fromkeys(schema.RELEASE_COLUMNS, ""),
                schema.SOURCE_FILE: episode.source,
                schema.SOURCE_EPISODE_ID: np.array([episode.episode_id], dtype=np.int64),
                schema.SOURCE_STEP: np.array([episode.steps[t]], dtype=np.int64),
                "task": episode.instruction,
            }
        )
        frame.update({column: values[t] for column, values in ecot_values.items()})
        if episode.phases is not None:
            frame[PHASE] = episode.phases[t]
        frames.append(frame)
    return frames


def ecot_columns(
    episode: Episode, labels: TrajectoryLabels, text: SegmentText, gripper_px: np.ndarray
) -> dict[str, list[str]]:
    """ECoT's per-frame values (`labels.ecot`), ECoT's `""` where a value is not known (yet): no PLAN
    before the subtasks are annotated, no MOVE for a 1-frame episode (ECoT fails on it), no VISIBLE
    OBJECTS without the source's boxes (simulator recordings have them), no MOVE REASONING unless the
    annotator was asked for it (`AnnotatorConfig.move_reasoning`) and answered."""
    length = len(episode)
    unknown = [ecot.MISSING] * length
    plan = ecot.plan_per_frame(text.subtasks, labels.segment_ids) if text.subtasks else unknown
    if text.move_reasons and len(text.move_reasons) != length:
        raise ValueError(f"{len(text.move_reasons)} move reasons for {length} frames")
    return {
        schema.ECOT_TASK: [episode.instruction] * length,
        schema.ECOT_PLAN: plan,
        schema.ECOT_VISIBLE_OBJECTS: _visible_objects(episode.object_boxes, length),
        schema.ECOT_SUBTASK_REASON: _per_frame(text.reasons, labels, "reasons"),
        schema.ECOT_SUBTASK: _per_frame(text.subtasks, labels, "subtasks"),
        schema.ECOT_MOVE_REASON: list(text.move_reasons) or unknown,
        schema.ECOT_MOVE: ecot.move_primitives(episode.states) if length > 1 else unknown,
        schema.ECOT_GRIPPER_POSITION: ecot.gripper_tracks(gripper_px),
    }


def _visible_objects(object_boxes: dict[str, np.ndarray] | None, length: int) -> list[str]:
    """Per frame, ECoT's VISIBLE OBJECTS of the boxes in view, on its 256-px image_0."""
    if object_boxes is None:
        return [ecot.MISSING] * length
    return [
        ecot.visible_objects(
            [
                (name, boxes[t] * ecot.IMAGE_SIZE)
                for name, boxes in object_boxes.items()
                if np.isfinite(boxes[t]).all()
            ]
        )
        for t in range(length)
    ]


def _per_frame(per_segment: tuple[str, ...], labels: TrajectoryLabels, name: str) -> list[str]:
    if not per_segment:
        return [""] * len(labels.segment_ids)
    if len(per_segment) != labels.num_segments:
        raise ValueError(f"{len(per_segment)} {name} for {labels.num_segments} segments")
    return [per_segment[i] for i in labels.segment_ids]
