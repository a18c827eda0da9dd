"""ECoT's MOVE primitives: one phrase per frame (`move forward left`, `rotate clockwise, close gripper`,
`stop`) from the end-effector states, by the rules of ECoT's `primitive_movements.py` (Zawalski et al.
2024, MichalZawalski/embodied-CoT @1813ad7; the facts are collected in `../shared/reference/ecot.md` §2).

- Window: frame t looks 3 steps ahead, `diff = s[min(t + 3, T - 1)] - s[t]`; the last frame repeats the one
  before it (§2.1).
- The translation is capped to an L1 norm of 0.09 m (so minor axes get diluted), rotations are divided by
  10, and each dimension counts when its difference is strictly beyond 0.03 (§2.2). There is no other
  dead-band, no smoothing and no angle wrapping.
- The arithmetic is ECoT's own (numpy 1, float32 states): the cap test and its factor in float64, the
  products and comparisons in float32 (§2.4), so frames on the thresholds read as ECoT read them.
"""

from __future__ import annotations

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
