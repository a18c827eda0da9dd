"""The builder on the real BridgeV2 sample: content read back through LeRobot, Emma columns, bad input."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.processor.converters import batch_to_transition
from lerobot.utils.collate import lerobot_collate_fn
from raw_fixtures import write_raw_trajectory
from tfrecord_edits import black_primary_camera, nan_state, short_actions

from lerobot_emma import schema
from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.bridge import read_rlds
from lerobot_emma.convert import BuildConfig, build, read_report
from lerobot_emma.convert.cli import main
from lerobot_emma.convert.finish import persistent_rows
from lerobot_emma.labels import ecot, parse_motion_plan


def _build(data_dir: Path, root: Path, **overrides) -> LeRobotDataset:
    build(BuildConfig(data_dir=data_dir, root=root, repo_id="test/bridge_emma", **overrides))
    return LeRobotDataset("test/bridge_emma", root=root)


@pytest.fixture(scope="module")
def source_episodes(bridge_rlds_sample: Path):
    return list(read_rlds(bridge_rlds_sample))


@pytest.fixture(scope="module")
def png_dataset(bridge_rlds_sample: Path, tmp_path_factory) -> LeRobotDataset:
    root = tmp_path_factory.mktemp("png") / "ds"
    annotator = AnnotatorConfig(move_reasoning=True, progress=False)
    return _build(
        bridge_rlds_sample,
        root,
        use_videos=False,
        cameras=["image_0", "image_1"],
        episodes_per_part=7,
        annotator=annotator,
    )


def _episode_rows(dataset: LeRobotDataset, index: int) -> list[dict]:
    start = int(dataset.meta.episodes["dataset_from_index"][index])
    stop = int(dataset.meta.episodes["dataset_to_index"][index])
    return [dataset[i] for i in range(start, stop)]


def test_every_episode_reads_back_exactly(png_dataset: LeRobotDataset, source_episodes):
    assert png_dataset.meta.total_episodes == 25 and png_dataset.meta.fps == 5
    for index, episode in enumerate(source_episodes):
        rows = _episode_rows(png_dataset, index)
        assert len(rows) == len(episode)
        for t, row in enumerate(rows):
            assert row["task"] == episode.instruction
            np.testing.assert_array_equal(row[schema.STATE].numpy(), episode.states[t])
            np.testing.assert_array_equal(row[schema.ACTION].numpy(), episode.actions[t])
            for camera in ("image_0", "image_1"):  # PNG frames are lossless: exact decoded JPEG pixels
                pixels = (row[f"observation.images.{camera}"].permute(1, 2, 0).numpy() * 255).round()
                np.testing.assert_array_equal(pixels.astype(np.uint8), episode.images[camera][t])
            assert row[schema.SOURCE_FILE] == episode.source
            assert int(row[schema.SOURCE_EPISODE_ID]) == episode.episode_id
            assert int(row[schema.SOURCE_STEP]) == t


def test_emma_columns_are_consistent(png_dataset: LeRobotDataset):
    for index in range(png_dataset.meta.total_episodes):
        rows = _episode_rows(png_dataset, index)
        segments = np.array([int(r[schema.SEGMENT_INDEX]) for r in rows])
        lookahead = np.array([int(r[schema.LOOKAHEAD_INDEX]) for r in rows])
        assert segments[0] == 0 and set(np.diff(segments).tolist()) <= {0, 1}
        last = segments == segments[-1]
        frames = np.arange(len(rows))
        assert (lookahead[~last] > frames[~last]).all() and (lookahead[last] == len(rows) - 1).all()
        for row in rows:
            parse_motion_plan(row[schema.MOTION_PLAN])
            assert torch.isnan(row[schema.GRIPPER_PX]).all()
            assert torch.isnan(row[schema.LOOKAHEAD_GRIPPER_PX]).all()
        # the (default, heuristic) annotation: one non-empty subtask and reason per segment
        for segment in np.unique(segments):
            texts = {
                (rows[t][schema.SUBTASK], rows[t][schema.REASON]) for t in np.flatnonzero(segments == segment)
            }
            assert len(texts) == 1 and all(next(iter(texts)))
        language = rows[0]["language_persistent"]
        starts = np.flatnonzero(np.diff(segments, prepend=-1))
        for style, column in (("motion", schema.MOTION_PLAN), ("subtask", schema.SUBTASK)):
            found = [r for r in language if r["style"] == style]
            assert [r["content"] for r in found] == [rows[s][column] for s in starts]
            assert [r["timestamp"] for r in found] == [float(rows[s]["timestamp"]) for s in starts]


def test_ecot_columns_follow_ecots_rules_and_the_report_counts_the_unknown(
    png_dataset: LeRobotDataset, source_episodes
):
    unknown = dict.fromkeys(schema.ECOT_COLUMNS, 0)
    for index, episode in enumerate(source_episodes):
        rows = _episode_rows(png_dataset, index)
        segments = [int(r[schema.SEGMENT_INDEX]) for r in rows]
        subtasks = [
            next(r[schema.SUBTASK] for r in rows if int(r[schema.SEGMENT_INDEX]) == s)
            for s in range(max(segments) + 1)
        ]
        assert [r[schema.ECOT_MOVE] for r in rows] == ecot.move_primitives(episode.states)
        assert [r[schema.ECOT_PLAN] for r in rows] == ecot.plan_per_frame(subtasks, segments)
        assert rows[0][schema.ECOT_PLAN] == ", ".join(subtasks)  # the whole plan at the start
        assert all(r[schema.ECOT_GRIPPER_POSITION] == "" for r in rows)  # no gripper pixel located
        # the heuristic annotator's MOVE REASONING joins the frame's MOVE to its SUBTASK
        for r in rows:
            move, subtask = r[schema.ECOT_MOVE], r[schema.SUBTASK]
            held = f"to {subtask}, the arm holds its pose for now"
            assert r[schema.ECOT_MOVE_REASON] == (
                held if move == "stop" else f"to {subtask}, the arm should {move} now"
            )
        for column in schema.ECOT_COLUMNS:
            unknown[column] += sum(r[column] == "" for r in rows)
    assert unknown[schema.ECOT_VISIBLE_OBJECTS] == png_dataset.meta.total_frames
    assert unknown[schema.ECOT_MOVE_REASON] == 0
    report = read_report(png_dataset.root)["ecot_unknown_frames"]
    assert report == {column: n for column, n in unknown.items() if n}


def test_emma_columns_survive_into_a_training_batch(png_dataset: LeRobotDataset):
    loader = torch.utils.data.DataLoader(png_dataset, batch_size=4, collate_fn=lerobot_collate_fn)
    transition = batch_to_transition(next(iter(loader)))
    observation = transition["observation"]
    for column in (schema.SEGMENT_INDEX, schema.LOOKAHEAD_INDEX, schema.GRIPPER_PX, schema.MOTION_PLAN):
        assert column in observation
    assert observation[schema.GRIPPER_PX].shape == (4, 2)
    assert len(observation[schema.MOTION_PLAN]) == 4 and isinstance(observation[schema.MOTION_PLAN][0], str)


def test_video_frames_match_within_codec_tolerance(bridge_rlds_sample: Path, tmp_path: Path, source_episodes):
    dataset = _build(bridge_rlds_sample, tmp_path / "ds", limit=3)
    assert dataset.meta.total_episodes == 3
    assert dataset.meta.features["observation.images.image_0"]["dtype"] == "video"
    for index in range(3):
        for t, row in enumerate(_episode_rows(dataset, index)):
            pixels = row["observation.images.image_0"].permute(1, 2, 0).numpy() * 255
            error = np.abs(pixels - source_episodes[index].images["image_0"][t]).mean()
            assert error < 12, f"episode {index} frame {t}: mean abs error {error:.1f}"


def test_relabelled_actions_are_state_differences_with_binary_gripper(
    bridge_rlds_sample: Path, tmp_path: Path
):
    dataset = _build(bridge_rlds_sample, tmp_path / "ds", limit=2, use_videos=False, action_mode="relabelled")
    source = next(iter(read_rlds(bridge_rlds_sample)))
    rows = _episode_rows(dataset, 0)
    assert len(rows) == len(source) - 1
    for t, row in enumerate(rows):
        expected = source.states[t + 1, :3] - source.states[t, :3]
        np.testing.assert_allclose(row[schema.ACTION][:3].numpy(), expected, atol=1e-7)
        assert float(row[schema.ACTION][6]) in (0.0, 1.0)


def test_bad_episodes_are_skipped_and_reported(rewrite_sample, tmp_path: Path, capsys):
    data_dir = rewrite_sample({2: nan_state, 5: short_actions, 9: black_primary_camera})
    shard = next(data_dir.glob("*.tfrecord-*"))
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # and one record fails its checksum
    shard.write_bytes(bytes(raw))
    root = tmp_path / "ds"
    assert (
        main([f"--data_dir={data_dir}", f"--root={root}", "--use_videos=false", "--episodes_per_part=4"]) == 0
    )
    report = read_report(root)
    assert report["converted"] == 21 and report["skipped"] == 4
    assert report["skipped_by_reason"] == {
        "invalid trajectory": 1,
        "malformed episode": 1,
        "missing images": 1,
        "corrupt record": 1,
    }
    reasons = {item["ordinal"]: item["reason"] for item in report["skipped_episodes"]}
    assert "NaN or inf" in reasons[2] and "10 states and 9 actions" in reasons[5]
    assert "missing images" in reasons[9]
    assert LeRobotDataset("local/bridge_emma", root=root).meta.total_episodes == 21
    printed = capsys.readouterr().out
    assert "21 episodes converted, 4 skipped" in printed and "corrupt record" in printed


def test_a_truncated_shard_keeps_the_episodes_before_the_cut(sample_copy: Path, tmp_path: Path):
    shard = next(sample_copy.glob("*.tfrecord-*"))
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    summary = build(BuildConfig(data_dir=sample_copy, root=tmp_path / "ds", use_videos=False))
    assert summary.converted == 12 and summary.by_reason == {"corrupt record": 2}
    assert "truncated" in summary.skipped[0]["reason"]
    assert "declares 25 (records 13..24 lost)" in summary.skipped[1]["reason"]


def test_subtask_and_plan_rows_appear_once_subtasks_exist():
    segments, stamps = np.array([0, 0, 1, 1, 1]), np.float32([0.0, 0.2, 0.4, 0.6, 0.8])
    motions = [f"plan {t}" for t in range(5)]
    rows = persistent_rows(segments, stamps, motions, ["reach", "reach", "grasp", "grasp", "grasp"])
    assert [(r["style"], r["content"], r["timestamp"]) for r in rows] == [
        ("motion", "plan 0", 0.0),
        ("plan", "1. reach\n2. grasp", 0.0),
        ("subtask", "reach", 0.0),
        ("motion", "plan 2", float(np.float32(0.4))),
        ("subtask", "grasp", float(np.float32(0.4))),
    ]
    assert [r["style"] for r in persistent_rows(segments, stamps, motions, [""] * 5)] == ["motion", "motion"]


def test_nothing_converted_is_a_failure(bridge_rlds_sample: Path, tmp_path: Path):
    root = tmp_path / "ds"
    assert main([f"--data_dir={bridge_rlds_sample}", f"--root={root}", "--cameras=[image_3]"]) == 1
    assert read_report(root)["skipped_by_reason"] == {"missing images": 25}


def test_an_existing_output_needs_resume_or_overwrite(bridge_rlds_sample: Path, tmp_path: Path):
    root = tmp_path / "ds"
    config = {"data_dir": bridge_rlds_sample, "root": root, "limit": 1, "use_videos": False}
    build(BuildConfig(**config))
    with pytest.raises(FileExistsError, match="--resume=true"):
        build(BuildConfig(**config))
    assert build(BuildConfig(**config, resume=True)).converted == 1  # finished: nothing to redo
    assert build(BuildConfig(**{**config, "limit": 2}, overwrite=True)).converted == 2


def test_dataset_card_documents_the_columns(png_dataset: LeRobotDataset):
    card = (Path(png_dataset.root) / "README.md").read_text()
    assert "license: cc-by-4.0" in card
    for column in schema.EMMA_COLUMNS:
        assert f"`{column}`" in card
    assert "`preset`: `paper`" in card


def test_raw_folders_convert_and_an_unsafe_pickle_is_skipped(tmp_path: Path):
    raw = tmp_path / "raw_bridge"
    group = raw / "bridge_data_v2/toykitchen/put_cup/2023-05-01_10-00-00/raw/traj_group0"
    for n in range(3):
        write_raw_trajectory(group / f"traj{n}", 6, cameras=(0,))
    (group / "traj1" / "policy_out.pkl").write_bytes(pickle.dumps([_Shell()]))
    root = tmp_path / "ds"
    summary = build(BuildConfig(source="raw", data_dir=raw, root=root, use_videos=False))
    assert summary.converted == 2 and summary.by_reason == {"malformed episode": 1}
    assert "refused to load global" in summary.skipped[0]["reason"]
    row = LeRobotDataset("local/bridge_emma", root=root)[0]
    assert row[schema.SOURCE_FILE].endswith("traj_group0/traj0") and row["task"] == "put cup in sink"


class _Shell:
    def __reduce__(self):
        return (os.system, ("true",))


def test_cli_names_a_data_dir_without_dataset_info(tmp_path: Path, capsys):
    from lerobot_emma.convert.cli import main

    status = main([f"--data_dir={tmp_path}", f"--root={tmp_path / 'out'}"])
    assert status == 2
    assert f"{tmp_path}: no dataset_info.json" in capsys.readouterr().err
