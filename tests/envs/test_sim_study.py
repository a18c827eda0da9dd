"""`scripts/sim_study.py` end to end at CI size: one training layout (one demo), a few
training steps per variant, a 3-step evaluation on the training layout and a held-out one; then a rerun
that resumes from every stage's output; one ablation stands for the three. No success bar: a 3-step tiny
policy does not act."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ABLATION = "emma_x w/o motion plan"
SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "sim_study.py"
FLAGS = [
    "--train-layouts=0",
    "--eval-layouts=1",
    "--demos-per-layout=1",
    "--steps=3",
    "--tiny-layers=2",
    "--batch-size=2",
    "--warmup-steps=1",
    "--episode-length=3",
    "--max-new-tokens=16",
    "--eval-batch-size=1",
    "--ablations",
    "--ecot",
    "--variants=openvla,emma_x,ecot,emma_x w/o motion plan,emma_x background",
]


def _study(out: Path, shared_dir: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EMMA_SHARED": str(shared_dir)}
    command = [sys.executable, str(SCRIPT), f"--out={out}", *FLAGS]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, env=env, cwd=out.parent)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    return log


def _frames(root: Path) -> dict[str, np.ndarray]:
    """A recorded dataset's actions, states, labels and expert phases, frame by frame."""
    tables = [pq.read_table(path) for path in sorted((root / "data").rglob("*.parquet"))]
    columns = (
        "action",
        "observation.state",
        "observation.ecot.move_reason",
        "observation.emma.segment_index",
        "observation.emma.subtask",
        "provenance.phase",
    )
    return {key: np.array([row for t in tables for row in t.column(key).to_pylist()]) for key in columns}


def test_sim_study_runs_end_to_end_and_resumes(sim_ready, shared_dir: Path, tmp_path: Path):
    out = tmp_path / "study"
    log = _study(out, shared_dir)
    study = json.loads((out / "study.json").read_text())
    rows = {(row["variant"], row["layouts"]): row for row in study["rows"]}
    assert set(rows) == {
        (variant, layouts)
        for variant in (
            "expert",
            "expert, MIN_MAX + 256-bin tokens",
            "emma_x",
            "openvla",
            "ecot",
            ABLATION,
            "emma_x background",
        )
        for layouts in ("train", "held-out")
    }
    assert rows["expert", "train"]["successes"] == {"0": False}  # 3 steps are too few, even for the expert
    for variant in ("emma_x", "openvla", "ecot"):
        assert set(rows[variant, "train"]["successes"]) == {"0"}
        assert set(rows[variant, "held-out"]["successes"]) == {"1"}
        assert 0.0 <= rows[variant, "train"]["action_accuracy"] <= 1.0
        assert 0.0 <= rows[variant, "train"]["greedy_exact"] <= 1.0
        assert set(rows[variant, "train"]["first_miss"]) == {"0"}  # the one training episode
        assert set(rows[variant, "train"]["first_frame_p"]) == {"0"}
        assert 0.0 < rows[variant, "train"]["first_frame_p"]["0"] < 1.0  # a probability, not a loss
        context, token = rows[variant, "train"]["first_frame_token"]["0"]  # which decision that is
        assert isinstance(context, str) and isinstance(token, str)
        assert (out / "train" / variant / "checkpoints" / "last" / "pretrained_model").is_dir()
    assert 0.0 <= rows["emma_x", "train"]["parse_rate"] <= 1.0
    assert 0.0 <= rows["ecot", "train"]["parse_rate"] <= 1.0
    ecot_config = out / "train" / "ecot" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    assert json.loads(ecot_config.read_text())["cot_format"] == "ecot"
    ablated = json.loads(
        (
            out
            / "train"
            / "emma_x_wo_motion_plan"
            / "checkpoints"
            / "last"
            / "pretrained_model"
            / "config.json"
        ).read_text()
    )
    assert ablated["without_motion_plan"] is True
    assert rows["openvla", "train"]["parse_rate"] is None
    demos = json.loads((out / "demos" / "meta" / "info.json").read_text())
    assert demos["total_episodes"] == 1
    move_reasons = _frames(out / "demos")["observation.ecot.move_reason"]
    assert all(reason.startswith("to ") for reason in move_reasons)  # ECoT's MOVE REASONING, heuristic
    expert, on_grid = (_frames(out / folder) for folder in ("demos_expert", "demos"))
    phase_changes = on_grid["provenance.phase"][1:] != on_grid["provenance.phase"][:-1]
    new_segments = np.diff(on_grid["observation.emma.segment_index"]) > 0
    assert phase_changes.any() and (new_segments[phase_changes]).all()  # --segments phases, the default
    assert on_grid["observation.emma.subtask"][0] == "reach the carrot"
    np.testing.assert_array_equal(on_grid["action"], expert["action"])  # the same labels (and grid) ...
    assert not np.array_equal(on_grid["observation.state"], expert["observation.state"])  # ... replayed
    assert "| emma_x | held-out | 0/1 (0%) |" in log
    assert "least likely target token" in log and "emma_x: min " in log
    background = rows["emma_x background", "train"]  # emma_x's weights, evaluated with the flag
    assert background["weights"] == "emma_x" and set(background["successes"]) == {"0"}
    assert "action_accuracy" not in background and "emma_x's checkpoint with" in log

    rerun = _study(out, shared_dir)
    assert "[demos]" in rerun and "exists: kept" in rerun
    assert rerun.count("checkpoint exists: kept") == 5  # the background row's emma_x once more
    assert "lerobot-eval on layouts" not in rerun
