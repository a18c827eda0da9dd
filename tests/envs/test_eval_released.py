"""`emma-eval-released` end to end on a tiny random checkpoint in the released layout: export with the
preset, `lerobot-eval` in the Bridge twins and in LIBERO, the table; the logs name the preset and the key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from policy_fixtures import write_released_checkpoint
from test_libero import CONFIG_DIR, LIBERO_MISSING

from lerobot_emma.study.released import main

ACTION = {"q01": [-0.03] * 6 + [0.0], "q99": [0.03] * 6 + [1.0], "mask": [True] * 6 + [False]}
NORM_STATS = {"bridge_orig": {"action": ACTION}, "libero_spatial_no_noops": {"action": ACTION}}


@pytest.fixture(scope="module")
def released(tmp_path_factory, llama2_tokenizer_model: Path) -> Path:
    folder = tmp_path_factory.mktemp("released") / "openvla-tiny"
    return write_released_checkpoint(folder, llama2_tokenizer_model, NORM_STATS)


@pytest.fixture
def eval_released(monkeypatch, capfd):
    """`emma-eval-released` in this process (its `emma-export-base` and `lerobot-eval` run as commands,
    as for a user); the log of all three."""
    for key, value in {
        "MUJOCO_GL": "egl",
        "PYOPENGL_PLATFORM": "egl",
        "LIBERO_CONFIG_PATH": str(CONFIG_DIR),
    }.items():
        monkeypatch.setenv(key, value)

    def run(released: Path, out: Path, *flags: str) -> str:
        main([f"--checkpoint={released}", "--device=cpu", f"--out={out}", "--episodes=1",
              "--policy_flag=--policy.dtype=float32", *flags])  # fmt: skip
        captured = capfd.readouterr()
        return captured.out + captured.err

    return run


@pytest.mark.parametrize(
    ("preset", "more"),
    [("openvla_release", []), ("emma_x_release", ["--policy_flag=--policy.max_new_tokens=12"])],
)
def test_a_released_checkpoint_in_the_bridge_twins(
    sim_ready, released, eval_released, tmp_path, preset, more
):
    flags = ["--tasks", "put_carrot_on_plate", "--eval_flag=--env.episode_length=2", *more]
    log = eval_released(released, tmp_path, f"--preset={preset}", *flags)
    assert f"emma: preset {preset}" in log and "norm_stats['bridge_orig']" in log
    [result] = json.loads((tmp_path / "results.json").read_text())["results"]
    assert result["task"] == "put_carrot_on_plate" and result["episodes"] == 1
    table = (tmp_path / "results.md").read_text()
    assert f"({preset})" in table and "| put_carrot_on_plate | " in table and "Octo-Base" in table


@pytest.mark.skipif(
    LIBERO_MISSING is not None,
    reason=f"{LIBERO_MISSING}: run `python -m lerobot_emma.setup.libero` (or `make sim-setup`)",
)
def test_a_released_libero_fine_tune_in_libero(released, eval_released, tmp_path):
    flags = ["--preset=openvla_libero_release", "--suite=libero_spatial", "--tasks", "0"]
    flags += ["--eval_flag=--env.episode_length=3"]
    log = eval_released(released, tmp_path, *flags)
    assert "emma: preset openvla_libero_release" in log
    assert "norm_stats['libero_spatial_no_noops']" in log
    [result] = json.loads((tmp_path / "results.json").read_text())["results"]
    assert result == {"task": "0", "episodes": 1, "successes": 0}  # a random model does not succeed
    assert "| 0 | 0/1 | 84.7 | 78.9 | 78.3 |" in (tmp_path / "results.md").read_text()
