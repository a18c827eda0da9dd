"""ECoT's MOVE primitives on hand-checked trajectories: window, L1 cap, thresholds, words and their order
(the cases of ../shared/reference/ecot.md §2, worked out by hand from ECoT's rules)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.labels.ecot_moves import move_phrase, move_primitives, move_signs


def _diff(**values: float) -> np.ndarray:
    names = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
    return np.array([values.get(name, 0.0) for name in names], dtype=np.float32)


@pytest.mark.parametrize(
    ("diff", "phrase"),
    [
        (_diff(x=0.08, y=0.025), "move forward"),  # capped to L1 0.09: y becomes 0.021, below 0.03
        (_diff(x=0.06, y=0.04), "move forward left"),  # capped: (0.054, 0.036), both count
        (
            _diff(x=-0.05, y=-0.04, roll=-0.5, yaw=-0.4, gripper=0.5),
            "move backward right, tilt down, rotate clockwise, open gripper",
        ),
        (_diff(z=0.031), "move up"),
        (_diff(z=-0.031, gripper=-0.9), "move down, close gripper"),
        (_diff(x=0.03), "stop"),  # exactly float32(0.03): comparisons are strict
        (_diff(yaw=0.3), "rotate counterclockwise"),  # float32(0.3) / 10 rounds above float32(0.03)
        (_diff(yaw=0.29), "stop"),  # rotations count from 0.3 rad over the window
        (_diff(pitch=0.5), "tilt up"),  # the pitch speaks only when the roll is still
        (_diff(roll=-0.5, pitch=0.5), "tilt down"),
        (_diff(yaw=-6.27), "rotate clockwise"),  # +3.14 -> -3.13: no angle wrapping
        (_diff(gripper=0.02), "stop"),
    ],
)
def test_phrase_of_a_state_difference(diff: np.ndarray, phrase: str):
    assert move_phrase(move_signs(diff)) == phrase


def test_each_frame_looks_three_steps_ahead_and_the_last_repeats():
    x = [0.0, 0.0, 0.0, 0.04, 0.08, 0.08]  # still for 3 steps, then 4 cm forward twice
    states = np.zeros((6, 7), dtype=np.float32)
    states[:, 0] = x
    states[5, 2] = -0.05  # the last step goes down
    # frame t: s[min(t + 3, 5)] - s[t]: x 0.04, 0.08, 0.08 (z -0.05), 0.04 (z -0.05), 0 (z -0.05)
    assert move_primitives(states) == [
        "move forward",
        "move forward",
        "move forward down",
        "move forward down",
        "move down",
        "move down",
    ]


def test_bad_tracks_are_named():
    with pytest.raises(ValueError, match="at least 2 frames"):
        move_primitives(np.zeros((1, 7)))
    with pytest.raises(ValueError, match=r"\(T, 7\)"):
        move_primitives(np.zeros((5, 6)))
