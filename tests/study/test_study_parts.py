"""The study's pieces that need no simulator: layout specs, the variants a flag set asks for, the report."""

from __future__ import annotations

import argparse

import pytest

from lerobot_emma.study.cli import parse_args
from lerobot_emma.study.common import Study, layouts, layouts_label, runs, seeds, slug
from lerobot_emma.study.evaluate import chunks
from lerobot_emma.study.report import table
from lerobot_emma.study.results import pooled
from lerobot_emma.study.variants import INFERENCE_VARIANTS, select


def test_layout_specs_runs_and_labels():
    assert layouts("0,3,5-7") == [0, 3, 5, 6, 7] and layouts("") == []
    assert runs([0, 1, 2, 5, 7, 8]) == [(0, 3), (5, 1), (7, 2)]
    assert layouts_label([0, 1, 2, 5]) == "0-2,5"
    assert slug("emma_x w/o look-ahead gripper") == "emma_x_wo_look_ahead_gripper"
    assert seeds("2000,1000,2000") == [2000, 1000]
    with pytest.raises(SystemExit, match="at least one seed"):
        seeds(" ")


def test_flags_pick_the_variants():
    trained, inference = select(parse_args([]))
    assert list(trained) == ["openvla", "emma_x"] and inference == {}
    trained, inference = select(parse_args(["--ecot", "--ablations", "--refresh-variants"]))
    assert len(trained) == 6 and len(inference) == 3
    trained, inference = select(parse_args(["--stale-reasoning"]))
    assert list(trained) == ["openvla", "emma_x", "emma_x stale reasoning", "emma_x aged stale reasoning"]
    assert trained["emma_x aged stale reasoning"][-1] == "--policy.stale_reasoning_age_input=true"
    assert {weights for weights, _ in inference.values()} == {"emma_x", *list(trained)[2:]}
    assert inference["emma_x stale reasoning background (defaults)"][1] == [
        "--policy.reasoning_refresh=background"
    ]
    assert (
        inference["emma_x every 5 steps (high level)"]
        == INFERENCE_VARIANTS["emma_x every 5 steps (high level)"]
    )
    assert len(inference) == 6
    trained, inference = select(parse_args(["--variants=emma_x,emma_x background"]))
    assert list(trained) == ["emma_x"] and list(inference) == ["emma_x background"]
    with pytest.raises(SystemExit, match="unknown variants \\['emma_y'\\]"):
        select(parse_args(["--variants=emma_y"]))


def test_the_report_counts_successes_and_names_failed_layouts():
    args = parse_args(["--train-layouts=0-1"])
    rows = [
        {"variant": "expert", "layouts": "train", "successes": {0: True, 1: True}},
        {
            "variant": "emma_x",
            "seed": 1000,
            "layouts": "train",
            "successes": {0: True, 1: False},
            "action_accuracy": 0.5,
            "greedy_exact": 0.25,
            "first_miss": {"0": None, "1": 3},
            "first_frame_p": {"0": 0.9, "1": 0.4},
            "parse_rate": 1.0,
            "train_s": 120.0,
            "s_per_episode": 2.0,
        },
    ]
    text = table(args, rows, {"train": [0, 1]}, pooled([{"rows": rows}]))
    assert text.startswith("## Closed-loop study in the Bridge sim (`emma-sim-study --train-layouts 0-1`)")
    assert "| expert | - | train | 2/2 (100%) | - | - | - | - | - |" in text
    assert "| emma_x | 1000 | train | 1/2 (50%) | 50.0% | 25.0% | 100% | 2.0 min | 2.0 |" in text
    assert "| emma_x | train | 1000 | 1/2 | 50% | 1-1 | 1/2 (50%) | 9%-91% |" in text  # Wilson 1/2
    assert "Failed training layouts: expert: none; emma_x, seed 1000: [1]" in text
    assert "emma_x, seed 1000: [None, 3]" in text
    assert "emma_x, seed 1000: min 0.40, median 0.90, 1 of 2 below 0.5" in text
    assert "`emma-sim-study " in text and isinstance(args, argparse.Namespace)


def test_eval_workers_share_each_run_of_layouts():
    study = Study(parse_args(["--eval-workers=3"]), train_seed=1000)
    assert chunks(study, list(range(24))) == [(0, 8), (8, 8), (16, 8)]
    study = Study(parse_args(["--eval-workers=2"]), train_seed=1000)
    assert chunks(study, [*range(7), 10, 11]) == [(0, 4), (4, 3), (10, 1), (11, 1)]
    assert Study(parse_args([]), train_seed=2000).checkpoint("emma_x").parts[-6:-3] == (
        "seed2000",
        "train",
        "emma_x",
    )
