"""Emma dataset columns: names, dtypes and shapes. The single source the builder and the policy import.

Emma columns are named `observation.emma.*` (ECoT's `observation.ecot.*`) because LeRobot's data loader
only carries `observation.*`, `action` and a few fixed keys into a training batch; provenance columns
(`provenance.*`) are for people and tools reading the dataset and need not reach the policy.
"""

from __future__ import annotations

BRIDGE_FPS = 5
ROBOT_TYPE = "widowx"
POSE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]

STATE = "observation.state"
ACTION = "action"
IMAGE_PREFIX = "observation.images."

SEGMENT_INDEX = "observation.emma.segment_index"
LOOKAHEAD_INDEX = "observation.emma.lookahead_index"
MOTION_PLAN = "observation.emma.motion_plan"
SUBTASK = "observation.emma.subtask"
REASON = "observation.emma.reason"
GRIPPER_PX = "observation.emma.gripper_px"
# A robot that knows its gripper pixel (the sim robot, a robot-side detector) reports it as two motor-like
# values, (x, y) fractions of width/height; LeRobot files them into `observation.state` by these names.
ROBOT_GRIPPER_PX = ("gripper_px.x", "gripper_px.y")
LOOKAHEAD_GRIPPER_PX = "observation.emma.lookahead_gripper_px"
# What a released dataset fixes that the columns above cannot say (`annotate.release`); "" elsewhere.
POLICY_BINS = "observation.emma.policy_bins"
VERBATIM_PROMPT = "observation.emma.verbatim_prompt"
VERBATIM_REASONING = "observation.emma.verbatim_reasoning"
# ECoT's per-frame values (`lerobot_emma.labels.ecot`), each the string ECoT writes after its tag; "" is
# ECoT's own value for an unknown field.
ECOT_TASK = "observation.ecot.task"
ECOT_PLAN = "observation.ecot.plan"
ECOT_VISIBLE_OBJECTS = "observation.ecot.visible_objects"
ECOT_SUBTASK_REASON = "observation.ecot.subtask_reason"
ECOT_SUBTASK = "observation.ecot.subtask"
ECOT_MOVE_REASON = "observation.ecot.move_reason"
ECOT_MOVE = "observation.ecot.move"
ECOT_GRIPPER_POSITION = "observation.ecot.gripper_position"

SOURCE_FILE = "provenance.file_path"
SOURCE_EPISODE_ID = "provenance.episode_id"
SOURCE_STEP = "provenance.step"

# column -> (LeRobot feature spec, what it means); images and state/action are added per dataset
EMMA_FEATURES: dict[str, tuple[dict, str]] = {
    SEGMENT_INDEX: (
        {"dtype": "int64", "shape": (1,), "names": None},
        "segment of this frame, 0..n-1 along the episode",
    ),
    LOOKAHEAD_INDEX: (
        {"dtype": "int64", "shape": (1,), "names": None},
        "frame index (within the episode) of the look-ahead state: first frame of the next segment, "
        "or the last frame in the last segment",
    ),
    MOTION_PLAN: (
        {"dtype": "string", "shape": (1,), "names": None},
        "3-D motion plan in words from this frame to the look-ahead frame",
    ),
    SUBTASK: (
        {"dtype": "string", "shape": (1,), "names": None},
        "subtask of the segment (empty until annotated)",
    ),
    REASON: (
        {"dtype": "string", "shape": (1,), "names": None},
        "why the subtask is done (empty until annotated)",
    ),
    GRIPPER_PX: (
        {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "gripper position in image_0, (x, y) as fractions of width and height; NaN until localised",
    ),
    LOOKAHEAD_GRIPPER_PX: (
        {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "gripper position at the look-ahead frame, same convention; NaN until localised",
    ),
    POLICY_BINS: (
        {"dtype": "string", "shape": (1,), "names": None},
        "the POLICIES block's action bins (0..255) as JSON `[[7 bins], ...]` where a release fixed them "
        "(Emma-X's: the actions up to the look-ahead frame); empty: the action column is binned",
    ),
    VERBATIM_PROMPT: (
        {"dtype": "string", "shape": (1,), "names": None},
        "a release's user message where task and gripper pixel do not render it; empty otherwise",
    ),
    VERBATIM_REASONING: (
        {"dtype": "string", "shape": (1,), "names": None},
        "a release's answer before `POLICIES:` where the columns do not render it; empty otherwise",
    ),
    ECOT_TASK: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT TASK: the instruction (ECoT's LLM restated it: its release's value when imported)",
    ),
    ECOT_PLAN: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT PLAN: the subtasks from this frame's segment to the last, joined by ', ' "
        "(empty until annotated)",
    ),
    ECOT_VISIBLE_OBJECTS: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT VISIBLE OBJECTS: `name [x0, y0, x1, y1], ...` on the 256-px image_0: simulator boxes or "
        "OWLv2 detections of the instruction's objects (empty: no boxes)",
    ),
    ECOT_SUBTASK_REASON: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT SUBTASK REASONING: the segment's reason (ECoT's release's value when imported)",
    ),
    ECOT_SUBTASK: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT SUBTASK: the segment's subtask (ECoT's release's value when imported)",
    ),
    ECOT_MOVE_REASON: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT MOVE REASONING: why this move (empty unless the annotator was asked, `move_reasoning`)",
    ),
    ECOT_MOVE: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT MOVE: the primitive movement over the next 3 steps, by ECoT's rules (e.g. `move forward left`)",
    ),
    ECOT_GRIPPER_POSITION: (
        {"dtype": "string", "shape": (1,), "names": None},
        "ECoT GRIPPER POSITION: this frame's gripper pixel and the next 4, `[x, y, ...]` on the 256-px "
        "image_0, unclamped (empty when one is unknown)",
    ),
    SOURCE_FILE: (
        {"dtype": "string", "shape": (1,), "names": None},
        "source of the episode: RLDS `episode_metadata/file_path` or the raw trajectory folder",
    ),
    SOURCE_EPISODE_ID: (
        {"dtype": "int64", "shape": (1,), "names": None},
        "episode id inside the source (RLDS `episode_metadata/episode_id`, raw `traj<N>`)",
    ),
    SOURCE_STEP: (
        {"dtype": "int64", "shape": (1,), "names": None},
        "step index of this frame in the source episode",
    ),
}
NAN_UNTIL_FILLED = (GRIPPER_PX, LOOKAHEAD_GRIPPER_PX)
EMMA_COLUMNS = tuple(EMMA_FEATURES)
# in ECoT's tag order: TASK, PLAN, VISIBLE OBJECTS, SUBTASK REASONING, SUBTASK, MOVE REASONING, MOVE,
# GRIPPER POSITION
ECOT_COLUMNS = (
    ECOT_TASK,
    ECOT_PLAN,
    ECOT_VISIBLE_OBJECTS,
    ECOT_SUBTASK_REASON,
    ECOT_SUBTASK,
    ECOT_MOVE_REASON,
    ECOT_MOVE,
    ECOT_GRIPPER_POSITION,
)
RELEASE_COLUMNS = (POLICY_BINS, VERBATIM_PROMPT, VERBATIM_REASONING)


def dataset_features(cameras: dict[str, tuple[int, int]], use_videos: bool) -> dict[str, dict]:
    """LeRobot `features` for a Bridge dataset with the given cameras ({name: (height, width)})."""
    image_dtype = "video" if use_videos else "image"
    features = {
        f"{IMAGE_PREFIX}{name}": {
            "dtype": image_dtype,
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        for name, (height, width) in cameras.items()
    }
    features[STATE] = {"dtype": "float32", "shape": (7,), "names": POSE_NAMES}
    features[ACTION] = {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES}
    features.update({name: spec for name, (spec, _) in EMMA_FEATURES.items()})
    return features
