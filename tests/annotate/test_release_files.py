"""The released files' readers and index on small hand-written files: what a good sample splits into, and
what every kind of broken file gives (a record rejected with its reason, or an error naming the byte)."""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import pytest

from lerobot_emma.annotate.release import ecot, emma_x
from lerobot_emma.annotate.release.index import ReleaseFileError, ReleaseIndex, ensure_index, index_path

USER = (
    "What action should the robot take to achieve the instruction\nINSTRUCTION: \n"
    "put the spoon in the pot\nCURRENT GRIPPER: [101, 57]\n"
)


def _sample(frame: int = 0, **fields) -> dict:
    return {
        "current_image_path": f"/data/bridge/raw/a/out.npy|12/im_{frame}.jpg",
        "user": USER,
        "assistant_reason_level": "REASONING: the pot is near.\nSUBTASK: reach the spoon.\n",
        "assistant_position_level": "NEXT GRIPPER: [120, -4]\n",
        "assistant_movement_level": "MOVEMENT:\nmove forward 3 steps; close gripper;\n",
        "assistant_action_policy": [[-1.5, -1.0, -0.99, 0.0, 0.5, 1.0, 2.0], [0.0] * 7],
        "delta_full_state": [0.01, 0.0, -0.02, 0.1, 0.0, 0.0, 1.0],
        **fields,
    }


def _index(tmp_path: Path, payload: str | bytes, reader=emma_x.read_samples) -> ReleaseIndex:
    source = tmp_path / "second_version.json"
    source.write_bytes(payload if isinstance(payload, bytes) else payload.encode())
    return ReleaseIndex(ensure_index(source, "emma_x", reader, tmp_path / "index"))


def test_a_sample_splits_into_our_fields_and_the_releases_bins():
    sample = emma_x.split_sample(0, _sample())
    assert sample.instruction == "put the spoon in the pot" and sample.gripper == (101, 57)
    assert (sample.reason, sample.subtask) == ("the pot is near.", "reach the spoon.")
    assert sample.gripper_next == (120, -4) and sample.movement == "move forward 3 steps; close gripper;"
    # digitize(clip(a), linspace(-1, 1, 256)) - 1 by hand (edges -1 + 2k/255): -1.5 and -1.0 -> d=1 -> 0;
    # -0.99 in [-0.992, -0.984) -> d=2 -> 1; 0.0 -> d=128 -> 127; 0.5 in [0.498, 0.506) -> d=192 -> 191;
    # 1.0 and 2.0 -> d=256 -> 255
    assert sample.policy_bins[0] == [0, 0, 1, 127, 191, 255, 255]
    assert sample.span == 2 and sample.renders


def test_a_block_the_templates_cannot_split_is_kept_verbatim_not_guessed():
    sample = emma_x.split_sample(0, _sample(assistant_reason_level="THINK: something else\n"))
    assert sample.reason is None and sample.subtask is None and not sample.renders
    assert sample.answer.startswith("THINK: something else\n\nNEXT GRIPPER")


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"user": 7}, "field 'user' must be a string, got int"),
        ({"user": "x" * (emma_x.MAX_TEXT + 1)}, "characters (limit 65,536)"),
        ({"assistant_action_policy": [[0.0] * 6]}, "7 finite numbers each"),
        ({"assistant_action_policy": []}, "non-empty list"),
        ({"delta_full_state": [0.0] * 6 + [True]}, "'delta_full_state' must be 7 finite numbers"),
        ({"current_image_path": "episode_12/frame_0.png"}, "is not '<file>|<id>/im_<i>.jpg'"),
    ],
)
def test_a_bad_sample_is_rejected_with_its_reason_and_the_others_kept(tmp_path, change, reason):
    index = _index(tmp_path, json.dumps([_sample(0), _sample(1, **change), _sample(2)]))
    assert sorted(index.records("/data/bridge/raw/a/out.npy|12")) == [0, 2]
    rejected = index.rejected("/data/bridge/raw/a/out.npy|12") or index.unkeyed_rejections()
    assert len(rejected) == 1 and rejected[0].startswith("sample 1: ") and reason in rejected[0]
    assert index.meta["records"] == "2" and index.meta["rejected"] == "1"


def test_an_unknown_key_is_ignored_and_a_duplicate_keeps_the_first(tmp_path):
    first, again = _sample(0, extra_field={"anything": 1}), _sample(0, user="a later copy")
    index = _index(tmp_path, json.dumps([first, again]))
    assert index.records("/data/bridge/raw/a/out.npy|12")[0]["user"] == USER
    assert index.rejected("/data/bridge/raw/a/out.npy|12") == [
        "sample 1: duplicate key (frame 0): the first one is kept"
    ]
    assert index.meta["duplicates"] == "1"


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (json.dumps([_sample(0), _sample(1)])[:-300], "not readable JSON at byte"),
        (b'[{"user": "caf\xe9"}]', "not readable JSON at byte"),
        ("", "not readable JSON at byte 0"),
        ("[]", "no emma_x records found"),
        ('{"not": "a list"}', "no emma_x records found"),
    ],
    ids=["truncated", "not-utf8", "empty", "no-samples", "wrong-top-level"],
)
def test_a_file_that_cannot_be_read_whole_is_an_error_naming_it_and_leaves_no_index(
    tmp_path, payload, message
):
    with pytest.raises(ReleaseFileError, match=message) as error:
        _index(tmp_path, payload)
    assert "second_version.json" in str(error.value)
    assert not [path.suffix for path in (tmp_path / "index").glob("*") if path.suffix != ".lock"]


def test_a_truncated_file_names_the_last_good_sample(tmp_path):
    text = json.dumps([_sample(0), _sample(1), _sample(2)])
    with pytest.raises(ReleaseFileError, match=r"after sample 1\)"):
        _index(tmp_path, text[: text.index('"current_image_path"', text.index("im_2.jpg") - 80) + 5])


def test_the_index_is_reused_until_the_file_changes(tmp_path):
    source = tmp_path / "second_version.json"
    source.write_text(json.dumps([_sample(0)]))
    first = ensure_index(source, "emma_x", emma_x.read_samples, tmp_path)
    assert ensure_index(source, "emma_x", emma_x.read_samples, tmp_path) == first
    source.write_text(json.dumps([_sample(0), _sample(1)]))
    second = ensure_index(source, "emma_x", emma_x.read_samples, tmp_path)
    assert second != first and second == index_path(source, "emma_x", tmp_path)
    assert sorted(ReleaseIndex(second).records("/data/bridge/raw/a/out.npy|12")) == [0, 1]


def _build_in_a_process(arguments: tuple[str, str]) -> str:
    source, index_dir = arguments
    return str(ensure_index(Path(source), "emma_x", emma_x.read_samples, Path(index_dir)))


def test_concurrent_tasks_build_the_index_once(tmp_path):
    source = tmp_path / "second_version.json"
    source.write_text(json.dumps([_sample(frame) for frame in range(200)]))
    with multiprocessing.get_context("spawn").Pool(3) as pool:
        paths = pool.map(_build_in_a_process, [(str(source), str(tmp_path / "index"))] * 3)
    assert len(set(paths)) == 1 and ReleaseIndex(Path(paths[0])).meta["records"] == "200"


def _ecot_file(episodes: dict) -> str:
    return json.dumps({"/data/bridge/raw/a/out.npy": episodes})


def test_ecots_values_are_its_loaders_strings():
    track = [[10, 20], [11, 21], [12, 22]]
    record = {
        "reasoning": {"1": {"task": " put it in ", "plan": "p", "move": "move left"}},
        "features": {"gripper_position": track, "bboxes": [[], [[0.7, "the pot", [1, 2, 30, 40]]]]},
    }
    values = ecot.step_values(record, 1)
    assert values["task"] == " put it in " and values["subtask"] == ""  # unstripped; absent -> ""
    assert values["gripper"] == "[11, 21, 12, 22, 12, 22, 12, 22, 12, 22]"  # the last pair repeated
    assert values["bboxes"] == "the pot [1, 2, 30, 40]"
    assert ecot.step_values(record, 0) is None and ecot.gripper_value(track, 3) == ""


@pytest.mark.parametrize(
    ("episode", "reason"),
    [
        ({"reasoning": {"x": {}}}, "reasoning step 'x' must be a step number"),
        ({"reasoning": {"0": {"move": ["left"]}}}, "field 'move' must be a string, got list"),
        ({"features": {"gripper_position": [[1.5, 2]]}}, "list of [x, y] integer pixels"),
        ({"reasoning": {"0": {"plan": "p" * (ecot.MAX_TEXT + 1)}}}, "characters (limit 65,536)"),
    ],
)
def test_a_bad_ecot_episode_is_rejected_with_its_reason(tmp_path, episode, reason):
    index = _index(tmp_path, _ecot_file({"3": episode, "4": {"reasoning": {}}}), ecot.read_episodes)
    assert list(index.records("/data/bridge/raw/a/out.npy|4")) == [-1]
    [rejected] = index.rejected("/data/bridge/raw/a/out.npy|3")
    assert reason in rejected
