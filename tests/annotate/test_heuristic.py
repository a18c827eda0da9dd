import numpy as np
import pytest

from lerobot_emma.annotate import AnnotationRequest, AnnotatorConfig, annotate_many, task_objects
from lerobot_emma.annotate.heuristic import TaskObjects, heuristic_annotation
from lerobot_emma.labels import binarize_gripper, label_trajectory
from lerobot_emma.labels.synthetic import synthetic_trajectories


@pytest.mark.parametrize(
    ("instruction", "expected"),
    [
        ("put carrot on plate", TaskObjects("carrot", "on", "plate")),
        ("put cup from counter or drying rack into sink", TaskObjects("cup", "into", "sink")),
        ("pick up the banana and put it in the bowl", TaskObjects("banana", "in", "bowl")),
        ("Put the red spoon on top of the towel.", TaskObjects("red spoon", "on top of", "towel")),
        ("take the spoon out of the pot", TaskObjects("spoon")),
        ("open the drawer", TaskObjects("drawer")),
        ("", TaskObjects("object")),
    ],
)
def test_task_objects(instruction, expected):
    assert task_objects(instruction) == expected


def synthetic_requests(count=6, instruction="put carrot on plate"):
    requests = []
    for i, trajectory in enumerate(synthetic_trajectories(count, length=38, seed=3)):
        labels = label_trajectory(trajectory.states, trajectory.actions)
        requests.append(
            AnnotationRequest(
                key=f"synthetic|{i}",
                instruction=instruction,
                segment_ids=labels.segment_ids,
                frames=np.zeros((len(labels.segment_ids), 8, 8, 3), np.uint8),
                states=trajectory.states,
                actions=trajectory.actions,
            )
        )
    return requests


def gripper_events(request, segment):
    """'grasp' / 'release' for each change of the binarised gripper action landing in `segment`."""
    command = binarize_gripper(request.actions[:, 6])
    frames = np.flatnonzero(request.segment_ids == segment)
    changes = np.diff(command)[max(frames[0] - 1, 0) : frames[-1]]
    return ["grasp" if c < 0 else "release" for c in changes[changes != 0]]


def test_one_grounded_pair_per_segment_with_grasp_and_release_where_the_gripper_acts():
    for request in synthetic_requests():
        subtasks, reasons = heuristic_annotation(request)
        assert len(subtasks) == len(reasons) == request.num_segments
        assert all(reasons)
        for segment, subtask in enumerate(subtasks):
            events = gripper_events(request, segment)
            if events == ["grasp"]:
                assert subtask == "grasp the carrot"
            elif events == ["release"]:
                assert subtask == "release the carrot"
                assert "plate" in reasons[segment]
            else:
                assert not events
                assert "grasp" not in subtask and "release" not in subtask
        assert subtasks.count("grasp the carrot") == 1
        assert subtasks.count("release the carrot") == 1
        grasp, release = subtasks.index("grasp the carrot"), subtasks.index("release the carrot")
        assert all(s == "reach the carrot" for s in subtasks[:grasp])
        assert all("carrot" in s for s in subtasks[grasp:release])
        assert all(s == "retreat" for s in subtasks[release + 1 :])


def test_holding_segments_follow_the_motion():
    request = synthetic_requests(1)[0]
    length = len(request.segment_ids)
    states = np.zeros((length, 7), np.float32)
    states[:, 2] = np.linspace(0, 0.1, length)  # straight up
    actions = np.zeros((length, 7), np.float32)  # gripper closed throughout
    lifted = AnnotationRequest(
        "k", "put carrot on plate", np.zeros(length, np.int64), request.frames, states, actions
    )
    assert heuristic_annotation(lifted)[0] == ("lift the carrot",)
    states[:, 2] = np.linspace(0.1, 0, length)
    assert heuristic_annotation(lifted) == (
        ("place the carrot on the plate",),
        ("the gripper holds the carrot and lowers it toward the plate",),
    )
    states[:, 2] = 0
    states[:, 1] = np.linspace(0, 0.1, length)
    assert heuristic_annotation(lifted) == (
        ("move the carrot toward the plate",),
        ("the gripper holds the carrot and carries it left",),
    )


def test_directions_are_named_in_axis_order_whatever_moved_most():
    """Two reaches in the same directions read the same, although a different axis moved most."""
    request = synthetic_requests(1)[0]
    length = len(request.segment_ids)
    actions = np.ones((length, 7), np.float32)  # gripper open throughout: reaching
    reasons = []
    for forward, left, up in ((0.08, -0.02, -0.03), (0.02, -0.08, -0.03), (0.02, -0.03, -0.08)):
        states = np.zeros((length, 7), np.float32)
        states[:, :3] = np.linspace(0, 1, length)[:, None] * np.array([forward, left, up], np.float32)
        reach = AnnotationRequest(
            "k", "put carrot on plate", np.zeros(length, np.int64), request.frames, states, actions
        )
        reasons += heuristic_annotation(reach)[1]
    assert reasons == ["the gripper is open and moving forward and right and down toward the carrot"] * 3
    states[:, 1] = 0.005  # under 1 cm: not named
    (reason,) = heuristic_annotation(reach)[1]
    assert reason == "the gripper is open and moving forward and down toward the carrot"


def test_heuristic_backend_through_annotate_many_needs_no_network():
    requests = synthetic_requests(3)
    results = list(annotate_many(requests, AnnotatorConfig(progress=False)))
    assert [r.key for r in results] == [r.key for r in requests]
    assert all(r.ok and len(r.subtasks) == q.num_segments for r, q in zip(results, requests, strict=True))
