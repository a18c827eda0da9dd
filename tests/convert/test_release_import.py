"""`emma-build-dataset --annotations.* --ecot_features.*` on release-format files written for the real
BridgeV2 sample (`release_fixtures`): every imported column against the files, the training ids against
the releases' own assembly, the build report, and broken files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from dataset_rows import assert_same_rows
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features
from policy_fixtures import raw_batch, tiny_config
from release_fixtures import (
    AT_EPISODE,
    AT_VALUE,
    EXTRA_TRAJECTORY,
    MISSING_EPISODE,
    SHORT_EPISODE,
    TAGS,
    UNICODE_EPISODE,
    UNICODE_REASON,
    ReleaseFiles,
    ecot_training_ids,
    release_training_ids,
)

from lerobot_emma import schema
from lerobot_emma.annotate.release import EcotFeaturesConfig, ReleasedAnnotationsConfig
from lerobot_emma.convert import BuildConfig, build, read_report
from lerobot_emma.policy.processor_emma import ATTENTION_MASK, INPUT_IDS, make_emma_pre_post_processors

REPO_ID = "local/bridge_emma"


@pytest.fixture(scope="module")
def release(bridge_rlds_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> ReleaseFiles:
    return ReleaseFiles.write(bridge_rlds_sample, tmp_path_factory.mktemp("release"))


def _config(
    release: ReleaseFiles, root: Path, tag: str = "aug_multiple_policy", ecot: bool = True, **kw
) -> BuildConfig:
    return BuildConfig(
        data_dir=kw.pop("data_dir"),
        root=root,
        use_videos=False,
        action_mode="relabelled",
        annotations=ReleasedAnnotationsConfig(
            source="emma_x_gcot", path=release.root / "Emma-X-GCOT", tag=tag, index_dir=root.parent / "index"
        ),
        ecot_features=EcotFeaturesConfig(
            path=release.ecot_file if ecot else None, index_dir=root.parent / "index"
        ),
        **kw,
    )


@pytest.fixture(scope="module")
def built(
    release: ReleaseFiles, bridge_rlds_sample: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    roots = {}
    for tag in TAGS:
        root = tmp_path_factory.mktemp(tag) / "ds"
        build(_config(release, root, tag, data_dir=bridge_rlds_sample))
        roots[tag] = root
    return roots


def _episodes(root: Path) -> dict[str, list[dict]]:
    dataset = LeRobotDataset(REPO_ID, root=root)
    frames: dict[str, list[dict]] = {}
    for i in range(len(dataset)):
        row = dataset[i]
        frames.setdefault(_key(row), []).append(row)
    return frames


def _on_224(fraction: torch.Tensor) -> list[int]:
    return [int(v) for v in (fraction.double() * 224).tolist()]


@pytest.mark.parametrize("tag", TAGS)
def test_every_imported_column_is_the_releases(built, release, tag):
    episodes, expected = _episodes(built[tag]), release.expected(tag)
    missing = release.episodes[MISSING_EPISODE].key  # annotated here (another test)
    assert set(episodes) - {missing} == set(expected)  # the short episode is skipped
    for key, samples in expected.items():
        rows = episodes[key]
        assert len(rows) == len(samples)
        for row, sample in zip(rows, samples, strict=True):
            frame = int(sample["current_image_path"].rsplit("_", 1)[1].removesuffix(".jpg"))
            assert int(row[schema.SOURCE_STEP]) == frame + 1  # release frame i is RLDS step i + 1
            reason, subtask = sample["assistant_reason_level"][len("REASONING: ") : -1].split("\nSUBTASK: ")
            assert (row[schema.REASON], row[schema.SUBTASK]) == (reason, subtask)
            assert row[schema.MOTION_PLAN] == sample["assistant_movement_level"][len("MOVEMENT:\n") : -1]
            user_pixel = json.loads(sample["user"].rsplit("CURRENT GRIPPER: ", 1)[1])
            assert _on_224(row[schema.GRIPPER_PX]) == user_pixel
            assert _on_224(row[schema.LOOKAHEAD_GRIPPER_PX]) == json.loads(
                sample["assistant_position_level"][14:]
            )
            bins = (
                np.digitize(np.clip(sample["assistant_action_policy"], -1, 1), np.linspace(-1, 1, 256)) - 1
            ).tolist()
            assert json.loads(row[schema.POLICY_BINS]) == bins
            assert row[schema.VERBATIM_PROMPT] == row[schema.VERBATIM_REASONING] == ""
            ecot = release.ecot_values(key, frame)
            assert (
                row[schema.ECOT_TASK] == ecot["task"] and row[schema.ECOT_MOVE_REASON] == ecot["move_reason"]
            )
            assert row[schema.ECOT_GRIPPER_POSITION] == ecot["gripper"]
            assert row[schema.ECOT_VISIBLE_OBJECTS] == ecot["bboxes"]
            assert (row[schema.ECOT_SUBTASK], row[schema.ECOT_SUBTASK_REASON]) == (
                ecot["subtask"],
                ecot["subtask_reason"],
            )


def test_segments_and_look_ahead_frames_are_the_releases(built, release):
    """aug/multiple: a segment ends where the look-ahead frame changes; single: where the text changes.
    Either way the fixture's segments come back, and each frame's look-ahead index points at its target
    frame, or one past the last frame for the release's last frame (which has no sample)."""
    by_key = {e.key: e for e in release.episodes}
    for tag in TAGS:
        episodes, expected = _episodes(built[tag]), release.expected(tag)
        for key, samples in expected.items():
            rows = episodes[key]
            frames = [int(row[schema.SOURCE_STEP]) - 1 for row in rows]
            assert [int(row[schema.SEGMENT_INDEX]) for row in rows] == [
                by_key[key].segments[f] for f in frames
            ]
            targets = [f + len(s["assistant_action_policy"]) for f, s in zip(frames, samples, strict=True)]
            lookahead = [frames.index(t) if t in frames else len(rows) for t in targets]
            assert [int(row[schema.LOOKAHEAD_INDEX]) for row in rows] == lookahead
            assert lookahead[-1] == len(rows)


def _training_ids(root: Path, tokenizer_model: Path, cot_format: str) -> tuple[list[list[int]], list[dict]]:
    dataset = LeRobotDataset(REPO_ID, root=root)
    config = tiny_config(tokenizer_model, cot_format=cot_format)
    features = dataset_to_policy_features(dataset.meta.features)
    config.input_features = {k: f for k, f in features.items() if k != "action"}
    config.output_features = {"action": features["action"]}
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    ids, rows = [], []
    for start in range(0, len(dataset), 16):
        indices = list(range(start, min(start + 16, len(dataset))))
        batch = pre(raw_batch(dataset, indices))
        for b, index in enumerate(indices):
            ids.append(batch[INPUT_IDS][b, : int(batch[ATTENTION_MASK][b].sum())].tolist())
            rows.append(dataset[index])
    return ids, rows


@pytest.mark.parametrize("tag", TAGS)
def test_emma_x_training_ids_are_the_releases_own(built, release, tag, llama2_tokenizer_model):
    """Byte for byte: our processor's ids from the imported columns equal the release loader's."""
    from lerobot_emma.model import load_llama2_tokenizer

    tokenizer = load_llama2_tokenizer(llama2_tokenizer_model)
    ids, rows = _training_ids(built[tag], llama2_tokenizer_model, "emma_x")
    samples = {
        (key, int(sample["current_image_path"].rsplit("_", 1)[1].removesuffix(".jpg")) + 1): sample
        for key, episode in release.expected(tag).items()
        for sample in episode
    }  # by (episode, RLDS step)
    compared = 0
    for got, row in zip(ids, rows, strict=True):
        sample = samples.get((_key(row), int(row[schema.SOURCE_STEP])))
        if sample is not None:  # not the episode the release lacks
            assert got == release_training_ids(tokenizer, sample)
            compared += 1
    assert compared == len(samples)


def _key(row: dict) -> str:
    return f"{row[schema.SOURCE_FILE]}|{int(row[schema.SOURCE_EPISODE_ID])}"


def test_ecot_training_ids_are_ecots_own_but_an_at_sign_is_kept(built, release, llama2_tokenizer_model):
    from lerobot_emma.model import load_llama2_tokenizer

    tokenizer = load_llama2_tokenizer(llama2_tokenizer_model)
    ids, rows = _training_ids(built["aug_multiple_policy"], llama2_tokenizer_model, "ecot")
    at_key, missing = release.episodes[AT_EPISODE].key, release.episodes[MISSING_EPISODE].key
    for got, row in zip(ids, rows, strict=True):
        key = _key(row)
        if key == missing:  # in neither release: annotated here, ECoT's columns by our rules
            continue
        values = release.ecot_values(key, int(row[schema.SOURCE_STEP]) - 1)
        expected = ecot_training_ids(tokenizer, row["task"], values, got[-8:-1])
        if AT_VALUE in values.values():  # ECoT's loader splits the value on its `@`s; ours keeps it whole
            assert key == at_key and got != expected and AT_VALUE in tokenizer.decode(got)
        else:
            assert got == expected


def test_the_report_counts_what_the_release_lacks_and_what_it_has_beyond_the_input(built, release):
    report = read_report(built["aug_multiple_policy"])
    section = report["release"]
    missing = release.episodes[MISSING_EPISODE].key
    assert section["input_episodes_not_in_the_release"] == {"count": 1, "first": [missing]}
    assert section["release_trajectories_not_in_the_input"] == {"count": 1, "first": [EXTRA_TRAJECTORY]}
    assert report["skipped_by_reason"] == {"release mismatch": 1}
    [skipped] = report["skipped_episodes"]
    assert (
        skipped["key"] == release.episodes[SHORT_EPISODE].key and "frame-count mismatch" in skipped["reason"]
    )
    assert section["files"]["emma_x"]["duplicates"] == 0 and section["files"]["emma_x"]["rejected"] == 0
    assert section["frames"]["ECoT values holding '@'"] == 1
    assert "look-ahead" in section["last_frame"]
    assert report["converted"] == 25 - 1  # the short episode; the missing one is annotated here
    root = built["aug_multiple_policy"]
    assert json.loads((root / "meta" / "emma_x_release_statistics.json").read_text())["Q99"] == [1.0] * 7


def test_an_input_episode_the_release_lacks_is_annotated_here_or_skipped(
    built, release, bridge_rlds_sample, tmp_path
):
    missing = release.episodes[MISSING_EPISODE].key
    frames = _episodes(built["aug_multiple_policy"])
    assert missing not in release.expected("aug_multiple_policy") and missing in frames  # the heuristic's
    assert len(frames[missing]) == 10 - 1 and frames[missing][0][schema.POLICY_BINS] == ""
    unicode_rows = frames[release.episodes[UNICODE_EPISODE].key]
    assert unicode_rows[0][schema.REASON] == UNICODE_REASON
    root = tmp_path / "ds"
    build(_config(release, root, data_dir=bridge_rlds_sample, skip_unreleased=True))
    report = read_report(root)
    assert report["skipped_by_reason"] == {"release mismatch": 1, "not in the release": 1}


def test_a_sharded_build_imports_the_same_rows_and_report(built, release, bridge_rlds_sample, tmp_path):
    """4 datatrove tasks on 2 workers look up their own episodes in the one shared index."""
    pytest.importorskip("datatrove", reason="the scale extra is not installed: pip install -e '.[scale]'")
    from lerobot_emma.convert.cli import main

    root = tmp_path / "ds"
    index = built["aug_multiple_policy"].parent / "index"  # the one the single-process build made
    args = [
        f"--data_dir={bridge_rlds_sample}", f"--root={root}", "--use_videos=false",
        "--action_mode=relabelled",
        "--annotations.source=emma_x_gcot", f"--annotations.path={release.root / 'Emma-X-GCOT'}",
        f"--annotations.index_dir={index}", f"--ecot_features.path={release.ecot_file}",
        f"--ecot_features.index_dir={index}", "--executor=local", "--num_shards=4", "--workers=2",
    ]  # fmt: skip
    assert main(args) == 0
    assert_same_rows(root, built["aug_multiple_policy"], REPO_ID)
    sharded, single = read_report(root), read_report(built["aug_multiple_policy"])
    assert sharded["release"] == single["release"]
    assert sharded["skipped_by_reason"] == single["skipped_by_reason"]
