"""Rollouts as a source of Episodes: the builder writes them with the Bridge columns, the known gripper
track and the expert's phases. The first test needs no simulator; the others use two short recordings."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from policy_fixtures import run_module

from lerobot_emma import schema
from lerobot_emma.convert import BuildConfig, build
from lerobot_emma.convert.episodes import KNOWN_TRACK, SkipEpisode
from lerobot_emma.convert.frames import PHASE
from lerobot_emma.episode import Episode, EpisodeCandidate, EpisodeSource
from lerobot_emma.labels import ecot, label_trajectory

REPO_ID = "local/sim_expert"


def _episode(seed: int, length: int = 12) -> Episode:
    """A synthetic pick-and-place-like episode with a known gripper track and phases."""
    t = np.linspace(0.0, 1.0, length, dtype=np.float32)
    zero = np.zeros_like(t)
    states = np.column_stack([0.3 + 0.1 * t, 0.05 * np.sin(3 * t), 0.1 - 0.05 * t, zero, zero, zero, t < 0.5])
    actions = np.vstack([np.diff(states, axis=0), np.zeros((1, 7))]).astype(np.float32)
    actions[:, 6] = states[:, 6]
    return Episode(
        instruction="put carrot on plate",
        states=states.astype(np.float32),
        actions=actions,
        images={"image_0": np.full((length, 16, 16, 3), 40 * seed, dtype=np.uint8)},
        source="maniskill3/PutCarrotOnPlateInScene-v1",
        episode_id=seed,
        gripper_px=np.column_stack([0.2 + 0.5 * t, 0.3 + 0.2 * t]).astype(np.float32),
        phases=tuple("approach" if x < 0.5 else "lift" for x in t),
    )


def _unsuccessful(decode_images: bool) -> Episode:
    raise SkipEpisode("unsuccessful rollout", "seed 2: the expert did not succeed")


def test_an_episode_source_goes_through_the_builder_stages(tmp_path: Path):
    def candidates():
        for seed in (0, 1):
            yield EpisodeCandidate(seed, f"seed {seed}", lambda _decode, seed=seed: _episode(seed))
        yield EpisodeCandidate(2, "seed 2", _unsuccessful)

    source = EpisodeSource(candidates=candidates, settings={"origin": "synthetic rollouts", "seeds": "0..2"})
    summary = build(BuildConfig(root=tmp_path / "ds", repo_id=REPO_ID, use_videos=False), source)
    assert summary.converted == 2
    assert [item["category"] for item in summary.skipped] == ["unsuccessful rollout"]  # the source's verdict
    columns = _columns(tmp_path / "ds")
    np.testing.assert_allclose(columns[schema.GRIPPER_PX][:12], _episode(0).gripper_px)  # kept, not localised
    assert list(columns[PHASE][:12]) == list(_episode(0).phases)
    report = json.loads((tmp_path / "ds" / "emma_build_report.json").read_text())
    assert report["gripper_notes"] == {KNOWN_TRACK: 2}
    assert report["settings"]["origin"] == "synthetic rollouts"
    assert (tmp_path / "ds" / "README.md").read_text().count("synthetic rollouts converted") == 1


def test_segments_from_the_phases_and_an_episode_without_them_skipped(tmp_path: Path):
    """`--dataset.segments=phases`: the segment column changes exactly where the phase (or gripper) does,
    and an episode that carries no phases is skipped and reported rather than cut some other way."""

    def without_phases(_decode: bool) -> Episode:
        return replace(_episode(2), phases=None)

    def candidates():
        yield EpisodeCandidate(0, "seed 0", lambda _decode: _episode(0, length=16))
        yield EpisodeCandidate(1, "seed 1", without_phases)

    cfg = BuildConfig(root=tmp_path / "ds", repo_id=REPO_ID, use_videos=False, segments="phases")
    summary = build(cfg, EpisodeSource(candidates=candidates, settings={"origin": "synthetic rollouts"}))
    assert summary.converted == 1
    assert [item["category"] for item in summary.skipped] == ["no phases"]
    columns = _columns(tmp_path / "ds")
    assert columns[schema.SEGMENT_INDEX].ravel().tolist() == [0] * 8 + [1] * 8  # approach, then lift
    report = json.loads((tmp_path / "ds" / "emma_build_report.json").read_text())
    assert report["settings"]["segments"] == "phases"
    assert "segments (the recording's own phases + gripper" in (tmp_path / "ds" / "README.md").read_text()


def test_build_config_rejects_an_unknown_segment_source(tmp_path: Path):
    with pytest.raises(ValueError, match="segments must be 'hdbscan' or 'phases'"):
        BuildConfig(root=tmp_path, repo_id=REPO_ID, segments="clusters")


def _columns(root: Path) -> dict[str, np.ndarray]:
    table = LeRobotDataset(REPO_ID, root=root).hf_dataset.with_format("numpy")
    return {name: table[name][:] for name in table.column_names}


def test_recorded_demos_load_with_the_bridge_columns(sim_dataset: Path):
    dataset = LeRobotDataset(REPO_ID, root=sim_dataset)
    assert dataset.meta.total_episodes == 2
    assert dataset.meta.fps == schema.BRIDGE_FPS and dataset.meta.robot_type == schema.ROBOT_TYPE
    expected = set(schema.dataset_features({"image_0": (256, 256)}, use_videos=False)) | {PHASE}
    assert expected <= set(dataset.meta.features)
    frame = dataset[0]
    assert frame["observation.images.image_0"].shape == (3, 256, 256)
    assert frame["task"] == "put carrot on plate"
    columns = _columns(sim_dataset)
    pixels = columns[schema.GRIPPER_PX]
    assert np.isfinite(pixels).all() and ((pixels > 0) & (pixels < 1)).all()
    assert set(columns[schema.SOURCE_FILE]) == {"maniskill3/PutCarrotOnPlateInScene-v1"}
    assert sorted(set(columns[schema.SOURCE_EPISODE_ID].ravel())) == [0, 1]  # episode id = seed = layout
    assert columns[PHASE][0] == "approach"


def test_recorded_demos_carry_ecots_values_with_the_objects_boxes(sim_dataset: Path):
    columns = _columns(sim_dataset)
    for episode in (0, 1):
        rows = columns["episode_index"] == episode
        tracks = ecot.gripper_tracks(columns[schema.GRIPPER_PX][rows])
        assert list(columns[schema.ECOT_GRIPPER_POSITION][rows]) == tracks and all(tracks)
        assert list(columns[schema.ECOT_MOVE][rows]) == ecot.move_primitives(columns[schema.STATE][rows])
        for objects in columns[schema.ECOT_VISIBLE_OBJECTS][rows]:
            assert re.fullmatch(r"carrot \[\d+, \d+, \d+, \d+\], plate \[\d+, \d+, \d+, \d+\]", objects)


def test_recorded_demos_label_like_the_labeller(sim_dataset: Path):
    """The segment column is what `lerobot_emma.labels` computes from the written states and actions."""
    columns = _columns(sim_dataset)
    for episode in (0, 1):
        rows = columns["episode_index"] == episode
        labels = label_trajectory(columns[schema.STATE][rows], columns[schema.ACTION][rows])
        np.testing.assert_array_equal(columns[schema.SEGMENT_INDEX][rows].ravel(), labels.segment_ids)
        np.testing.assert_array_equal(columns[schema.LOOKAHEAD_INDEX][rows].ravel(), labels.lookahead)


def test_noops_are_still_arm_actions_that_keep_the_gripper_command():
    from lerobot_emma.envs.recorder import is_noop

    still_open = np.array([0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)
    assert is_noop(still_open, previous_gripper=1.0)
    assert not is_noop(still_open, previous_gripper=0.0)  # the gripper opens: kept
    assert not is_noop(still_open, previous_gripper=None)  # the first step: kept
    assert not is_noop(np.array([0, 0, 0.01, 0, 0, 0, 1.0]), previous_gripper=1.0)  # the arm moves


def test_record_config_takes_explicit_seeds_and_checks_them():
    import pytest

    from lerobot_emma.envs.recorder import RecordConfig

    assert RecordConfig(episodes_per_task=3, start_seed=5).seed_list == [5, 6, 7]
    assert RecordConfig(seeds=[0, 24, 48]).seed_list == [0, 24, 48]
    for bad in ({"seeds": [1, 1]}, {"seeds": [-1]}, {"action_noise": -0.1}, {"start_yaw": -0.1}):
        with pytest.raises(ValueError):
            RecordConfig(**bad)


def test_lerobot_train_ecot_on_recorded_demos(sim_dataset: Path, shared_dir: Path, tmp_path: Path):
    """ECoT's targets from simulator demos, whose GRIPPER POSITION and VISIBLE OBJECTS are all known."""
    output = tmp_path / "train"
    args = [
        "--policy.type=emma",
        "--policy.backbone=tiny",
        "--policy.cot_format=ecot",
        "--policy.dtype=float32",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={sim_dataset}",
        "--num_workers=0",
        "--steps=2",
        "--batch_size=2",
        "--log_freq=1",
        "--save_freq=2",
        f"--output_dir={output}",
    ]
    log = run_module("lerobot.scripts.lerobot_train", args, shared_dir, tmp_path)
    assert re.findall(r"step:(\d+) .*? loss:[0-9.]+", log) == ["1", "2"], log[-3000:]
    assert (output / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()
