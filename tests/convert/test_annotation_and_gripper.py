"""The builder with its annotator and gripper locator: a real local VLM server, failures, no weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from vlm_fixtures import FakeVLM, Reply, segment_count, valid_answer

from lerobot_emma import schema
from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.convert import BuildConfig, build, episodes, read_report
from lerobot_emma.gripper import GripperLocatorConfig
from lerobot_emma.gripper.detector import Detections
from lerobot_emma.gripper.ecot_track import ecot_track


def _rows(root: Path) -> list[dict]:
    dataset = LeRobotDataset("local/bridge_emma", root=root)
    return [dataset[i] for i in range(len(dataset))]


def test_subtasks_from_an_openai_compatible_server_reach_the_dataset(
    bridge_rlds_sample: Path, tmp_path: Path
):
    with FakeVLM() as vlm:
        vlm.script.append(Reply(text="no dictionary here"))  # the first episode's first answer is invalid
        annotator = AnnotatorConfig(
            backend="openai", base_url=f"{vlm.root}/v1", concurrency=2, progress=False
        )
        root = tmp_path / "ds"
        summary = build(
            BuildConfig(
                data_dir=bridge_rlds_sample, root=root, limit=3, use_videos=False, annotator=annotator
            )
        )
        hits = vlm.hits
    assert summary.converted == 3 and hits >= 4  # one retry after the invalid answer
    for row in _rows(root):
        segment = int(row[schema.SEGMENT_INDEX]) + 1
        assert (row[schema.SUBTASK], row[schema.REASON]) == (f"subtask {segment}", f"reason {segment}")
    assert (tmp_path / "ds.vlm_cache.sqlite").exists()  # a rerun would not ask again


def test_unanswered_move_reasons_keep_the_episode_with_ecots_empty_value_and_the_reason(
    bridge_rlds_sample: Path, tmp_path: Path
):
    def segments_only(body: dict) -> Reply:
        text = body["messages"][0]["content"][0]["text"]
        return (
            Reply("I would rather not.")
            if "<move_reason>" in text
            else Reply(valid_answer(segment_count(body)))
        )

    with FakeVLM() as vlm:
        vlm.default = segments_only
        annotator = AnnotatorConfig(
            backend="openai", base_url=f"{vlm.root}/v1", move_reasoning=True, max_attempts=2, progress=False
        )
        root = tmp_path / "ds"
        summary = build(
            BuildConfig(
                data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False, annotator=annotator
            )
        )
        asked = [seen.body["messages"][0]["content"][0]["text"] for seen in vlm.seen]
    moves = sum("<move_reason>" in text for text in asked)
    assert summary.converted == 2 and moves == 2 * (len(asked) - moves)  # per episode 1 + 2 attempts
    rows = _rows(root)
    assert all(row[schema.SUBTASK].startswith("subtask ") for row in rows)
    assert all(row[schema.ECOT_MOVE_REASON] == "" for row in rows)
    report = read_report(root)
    assert report["annotation_notes"] == {"move reasons: no dict": 2}
    assert report["ecot_unknown_frames"][schema.ECOT_MOVE_REASON] == len(rows)
    assert report["settings"]["annotator"].endswith("with ECoT move reasons")


def test_an_episode_whose_annotation_fails_is_skipped_not_written(bridge_rlds_sample: Path, tmp_path: Path):
    annotator = AnnotatorConfig(dry_run=True, progress=False)
    root = tmp_path / "ds"
    summary = build(BuildConfig(data_dir=bridge_rlds_sample, root=root, limit=2, annotator=annotator))
    assert summary.converted == 0 and summary.by_reason == {"annotation failed": 25}
    assert "dry run" in read_report(root)["skipped_episodes"][0]["reason"]


def test_without_detector_weights_gripper_pixels_stay_nan_with_the_reason(
    bridge_rlds_sample: Path, tmp_path: Path
):
    locator = GripperLocatorConfig(method="projection", owl_model=str(tmp_path / "no_such_model"))
    root = tmp_path / "ds"
    summary = build(
        BuildConfig(
            data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False, gripper_locator=locator
        )
    )
    assert summary.converted == 2
    assert all(np.isnan(row[schema.GRIPPER_PX].numpy()).all() for row in _rows(root))
    report = read_report(root)
    assert report["settings"]["gripper_locator"] == "projection"
    [(note, count)] = report["gripper_notes"].items()
    assert note.startswith("no detector weights available: pixels left NaN") and count == 2


class _Sweep:
    """A detector that finds the gripper on a sweep across the frame and misses every fourth frame."""

    def detect(self, frames: np.ndarray) -> Detections:
        t = np.arange(len(frames), dtype=np.float32)
        pixels = np.column_stack([0.2 + 0.05 * t, 0.7 - 0.03 * t]).astype(np.float32)
        pixels[::4] = np.nan
        return Detections(pixels, np.full((len(t), 4), np.nan, np.float32), np.ones(len(t), np.float32))


def test_the_default_locator_writes_ecots_track_and_the_card_names_the_pixel_rule(
    bridge_rlds_sample: Path, tmp_path: Path, monkeypatch
):
    monkeypatch.setattr(episodes, "load_detector", lambda config: _Sweep())
    root = tmp_path / "ds"
    build(BuildConfig(data_dir=bridge_rlds_sample, root=root, limit=2, use_videos=False))
    rows = _rows(root)
    for index in {int(row["episode_index"]) for row in rows}:
        frames = [row for row in rows if int(row["episode_index"]) == index]
        states = np.stack([row[schema.STATE].numpy() for row in frames])
        size = frames[0]["observation.images.image_0"].shape[-1]  # the sample's 64-px frames
        expected = ecot_track(states[:, :3], _Sweep().detect(np.zeros((len(frames), 1, 1, 3))).pixels * size)
        got = np.stack([row[schema.GRIPPER_PX].numpy() for row in frames]) * size
        np.testing.assert_allclose(got, expected.pixels, atol=1e-4)
    report = read_report(root)
    assert report["settings"]["gripper_locator"] == "ecot"
    assert report["settings"]["gripper_pixel_rule"] == "ecot"
    assert all(note.startswith("ecot track:") for note in report["gripper_notes"])
    assert "`gripper_pixel_rule`: `ecot`" in (root / "README.md").read_text()
