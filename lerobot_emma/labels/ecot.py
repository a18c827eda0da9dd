"""ECoT's per-frame reasoning values from our labels, as ECoT's data loader writes them after each tag
(Zawalski et al. 2024, MichalZawalski/embodied-CoT @1813ad7; the facts are in `../shared/reference/ecot.md`).

MOVE: one primitive phrase per frame (`move forward left`, `rotate clockwise, close gripper`, `stop`) from
the end-effector states, by the rules of ECoT's `primitive_movements.py` (§2):
- Window: frame t looks 3 steps ahead, `diff = s[min(t + 3, T - 1)] - s[t]`; the last frame repeats the one
  before it (§2.1).
- The translation is capped to an L1 norm of 0.09 m (so minor axes get diluted), rotations are divided by
  10, and each dimension counts when its difference is strictly beyond 0.03 (§2.2). There is no other
  dead-band, no smoothing and no angle wrapping.
- The arithmetic is ECoT's own (numpy 1, float32 states): the cap test and its factor in float64, the
  products and comparisons in float32 (§2.4), so frames on the thresholds read as ECoT read them.

PLAN: the remaining high-level steps, as ECoT's LLM is asked for them (§5.1): here the subtasks of the
frame's segment and the segments after it, in order, joined by `", "`.

GRIPPER POSITION: the gripper pixel of this frame and the next 4 on the 256 x 256 `image_0`, flattened as a
Python list, `[x_t, y_t, ..., x_t+4, y_t+4]`, the last pair repeated past the end of the episode
(`gripper_lookahead_n = 5`, §3.3); ints truncated toward zero, as ECoT's `astype(int)` (§3.2).

VISIBLE OBJECTS: `name [x0, y0, x1, y1]` per box, joined by `", "`, ints on the 256-px frame (§4.2).

A value that cannot be known (an unlocated gripper pixel, no boxes) is ECoT's own empty value `""` (§3.3,
§4.2), never an invented one. Filling unlocated frames is the gripper stage's job (its `ecot` method fills
them from the nearest detected frame, as ECoT does, §3.2); here a track that needs an unknown pixel is
left empty. A pixel off the image is written as it is, as ECoT writes whatever its fit predicts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

HORIZON = 3  # steps looked ahead
THRESHOLD = np.float32(0.03)
L1_CAP = 0.09
ROTATION_SCALE = 10
# (-1 word, +1 word) per dimension, in the order the phrase lists them (§2.3)
TRANSLATION_WORDS = (("backward", "forward"), ("right", "left"), ("down", "up"))
TILT_WORDS = ("tilt down", "tilt up")
ROTATE_WORDS = ("rotate clockwise", "rotate counterclockwise")
GRIPPER_WORDS = ("close gripper", "open gripper")
STOP = "stop"
GRIPPER_LOOKAHEAD = 5  # pixels per GRIPPER POSITION value: this frame and the next 4
IMAGE_SIZE = 256  # ECoT's pixels are on the 256 x 256 image_0
MISSING = ""  # ECoT's value for an unknown field


def move_signs(diff: np.ndarray) -> np.ndarray:
    """A 7-D state difference [dx, dy, dz, droll, dpitch, dyaw, dgripper] -> signs in {-1, 0, 1} of
    [x, y, z, tilt, yaw, gripper] (tilt: the roll's sign, or the pitch's when the roll's is 0)."""
    diff = np.asarray(diff, dtype=np.float32)
    translation, rotation, gripper = diff[:3], diff[3:6], diff[6:7]
    l1 = np.float32(np.float32(abs(translation[0]) + abs(translation[1])) + abs(translation[2]))
    if np.float64(l1) > L1_CAP:
        translation = translation * np.float32(L1_CAP / np.float64(l1))
    rotation = (rotation / np.float32(ROTATION_SCALE)).astype(np.float32)
    values = np.concatenate([translation, rotation, gripper]).astype(np.float32)
    signs = (values > THRESHOLD).astype(int) - (values < -THRESHOLD).astype(int)
    tilt = signs[3] if signs[3] else signs[4]
    return np.array([signs[0], signs[1], signs[2], tilt, signs[5], signs[6]])


def move_phrase(signs: np.ndarray) -> str:
    """Signs of [x, y, z, tilt, yaw, gripper] -> ECoT's phrase, e.g. `move backward right, tilt down`."""
    words = [pair[(s + 1) // 2] for pair, s in zip(TRANSLATION_WORDS, signs[:3], strict=True) if s]
    parts = [f"move {' '.join(words)}"] if words else []
    for pair, sign in ((TILT_WORDS, signs[3]), (ROTATE_WORDS, signs[4]), (GRIPPER_WORDS, signs[5])):
        if sign:
            parts.append(pair[(sign + 1) // 2])
    return ", ".join(parts) or STOP


def move_primitives(states: np.ndarray) -> list[str]:
    """One ECoT MOVE primitive per frame of a (T, 7) Bridge state track (xyz, roll/pitch/yaw, gripper with
    larger = open). ECoT fails on T = 1; here that is a clear error."""
    states = np.asarray(states, dtype=np.float32)
    if states.ndim != 2 or states.shape[1] != 7:
        raise ValueError(f"states must be (T, 7), got {states.shape}")
    if len(states) < 2:
        raise ValueError("ECoT's move primitives need at least 2 frames (ECoT itself fails on 1)")
    last = len(states) - 1
    phrases = [move_phrase(move_signs(states[min(t + HORIZON, last)] - states[t])) for t in range(last)]
    return [*phrases, phrases[-1]]


def plan_per_frame(subtasks: Sequence[str], segment_ids: Sequence[int]) -> list[str]:
    """Per frame: the subtasks from its segment to the last, joined by `", "` (empty subtasks skipped)."""
    if any(not 0 <= int(s) < len(subtasks) for s in segment_ids):
        raise ValueError(f"segment ids {sorted(set(map(int, segment_ids)))} for {len(subtasks)} subtasks")
    remaining = [", ".join(text for text in subtasks[i:] if text) for i in range(len(subtasks))]
    return [remaining[int(s)] for s in segment_ids]


def gripper_pixels(gripper_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) gripper positions as fractions of width and height -> (T, 2) int pixels on the 256 grid,
    truncated toward zero and not clamped, and (T,) whether each is known (not NaN)."""
    px = np.asarray(gripper_px, dtype=np.float64) * IMAGE_SIZE
    known = np.isfinite(px).all(axis=1)
    out = np.zeros(px.shape, dtype=np.int64)
    out[known] = np.trunc(px[known]).astype(np.int64)
    return out, known


def gripper_tracks(gripper_px: np.ndarray) -> list[str]:
    """One GRIPPER POSITION value per frame from (T, 2) image fractions (NaN = unknown): ECoT's list of
    this frame's pixel and the next 4, or `""` when one of them is unknown."""
    pixels, known = gripper_pixels(gripper_px)
    last = len(pixels) - 1
    tracks = []
    for t in range(len(pixels)):
        window = [min(t + k, last) for k in range(GRIPPER_LOOKAHEAD)]
        tracks.append(str([int(v) for v in pixels[window].reshape(-1)]) if known[window].all() else MISSING)
    return tracks


def visible_objects(boxes: Sequence[tuple[str, Sequence[float]]]) -> str:
    """`[(name, [x0, y0, x1, y1]), ...]` on the 256-px frame -> `name [x0, y0, x1, y1], ...`, ints
    truncated as ECoT's `astype(int)`, names verbatim; `""` for no boxes (§4.2)."""
    for name, box in boxes:
        if len(box) != 4:
            raise ValueError(f"box of {name!r} must be [x0, y0, x1, y1], got {box!r}")
    return ", ".join(f"{name} {[int(np.trunc(v)) for v in box]}" for name, box in boxes)
