"""ECoT's MOVE primitives on hand-checked trajectories: window, L1 cap, thresholds, words and their order
(the cases of ../shared/reference/ecot.md §2, worked out by hand from ECoT's rules)."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_emma.labels.ecot import (
    gripper_tracks,
    move_phrase,
    move_primitives,
    move_signs,
    plan_per_frame,
    visible_objects,
)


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


def test_plan_lists_the_remaining_subtasks_in_order():
    subtasks = ["reach the carrot", "grasp the carrot", "", "place the carrot on the plate"]
    assert plan_per_frame(subtasks, [0, 0, 1, 2, 3]) == [
        "reach the carrot, grasp the carrot, place the carrot on the plate",
        "reach the carrot, grasp the carrot, place the carrot on the plate",
        "grasp the carrot, place the carrot on the plate",
        "place the carrot on the plate",  # an empty subtask is skipped, not written as ", ,"
        "place the carrot on the plate",
    ]
    with pytest.raises(ValueError, match="segment ids"):
        plan_per_frame(["reach"], [0, 1])


def test_gripper_track_is_ecots_five_pixel_list_with_the_last_pair_repeated():
    # fractions of the 256-px image; 0.5 -> 128, 0.499 -> 127.74 truncated to 127, as ECoT's astype(int)
    px = np.array([[0.5, 0.25], [0.499, 0.3], [0.1, 0.9], [0.0, 0.999]], dtype=np.float32)
    tracks = gripper_tracks(px)
    assert tracks[0] == "[128, 64, 127, 76, 25, 230, 0, 255, 0, 255]"
    assert tracks[3] == "[0, 255, 0, 255, 0, 255, 0, 255, 0, 255]"
    assert len(tracks) == 4


def test_a_gripper_track_through_an_unknown_pixel_is_ecots_empty_value():
    centre = [0.5, 0.5]
    unknown = np.array([centre, centre, [np.nan, np.nan], *[centre] * 5])
    assert gripper_tracks(unknown)[:3] == ["", "", ""]  # frames 0-2 need frame 2's pixel
    assert gripper_tracks(unknown)[3] == str([128] * 10)


def test_an_off_image_pixel_is_written_as_ecots_fit_writes_it():
    # x = 1.0 is pixel 256, off the 256-px image; -0.02 * 256 = -5.12 truncates toward zero to -5
    off_image = np.array([[0.5, 0.5], [1.0, -0.02]])
    assert gripper_tracks(off_image) == [
        "[128, 128, 256, -5, 256, -5, 256, -5, 256, -5]",
        "[256, -5, 256, -5, 256, -5, 256, -5, 256, -5]",
    ]


def test_visible_objects_are_written_as_ecots_name_box_list():
    boxes = [("the carrot", [10.7, 20.2, 60.0, 80.9]), ("the plate", (100, 110, 250, 240))]
    assert visible_objects(boxes) == "the carrot [10, 20, 60, 80], the plate [100, 110, 250, 240]"
    assert visible_objects([]) == ""
    with pytest.raises(ValueError, match="x0, y0, x1, y1"):
        visible_objects([("the cup", [1, 2, 3])])
