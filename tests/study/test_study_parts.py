"""The study's pieces that need no simulator: layout specs, the variants a flag set asks for, the report."""

from __future__ import annotations

import argparse

import pytest

from lerobot_emma.study.cli import parse_args
from lerobot_emma.study.common import layouts, layouts_label, runs, slug
from lerobot_emma.study.report import table
from lerobot_emma.study.variants import select


def test_layout_specs_runs_and_labels():
    assert layouts("0,3,5-7") == [0, 3, 5, 6, 7] and layouts("") == []
    assert runs([0, 1, 2, 5, 7, 8]) == [(0, 3), (5, 1), (7, 2)]
    assert layouts_label([0, 1, 2, 5]) == "0-2,5"
    assert slug("emma_x w/o look-ahead gripper") == "emma_x_wo_look_ahead_gripper"


def test_flags_pick_the_variants():
    trained, inference = select(parse_args([]))
    assert list(trained) == ["openvla", "emma_x"] and inference == {}
    trained, inference = select(parse_args(["--ecot", "--ablations", "--refresh-variants"]))
    assert len(trained) == 6 and len(inference) == 3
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
    text = table(args, rows, {"train": [0, 1]})
    assert "| expert | train | 2/2 (100%) | - | - | - | - | - |" in text
    assert "| emma_x | train | 1/2 (50%) | 50.0% | 25.0% | 100% | 2.0 min | 2.0 |" in text
    assert "Failed training layouts: expert: none; emma_x: [1]" in text
    assert "emma_x: [None, 3]" in text and "emma_x: min 0.40, median 0.90, 1 of 2 below 0.5" in text
    assert "`emma-sim-study " in text and isinstance(args, argparse.Namespace)
