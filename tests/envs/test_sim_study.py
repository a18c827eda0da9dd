"""The package as a user installs it: the wheel built from this checkout, `pip install`ed into a fresh venv,
then `emma-sim-setup` and a CI-sized `emma-sim-study` from an empty folder, no checkout on `sys.path`.

The study at CI size: one training layout (one demo), a few training steps per variant, a 3-step evaluation
on the training layout and a held-out one; then a rerun that resumes from every stage's output; one
ablation stands for the three. No success bar: a 3-step tiny policy does not act.

The fresh venv gets the wheel alone (`--no-deps`): the dependencies (torch, lerobot, mani-skill, ... some
GB) are this environment's, seen through a `.pth` line, which adds their folder to `sys.path` without
running the `.pth` files in it, so the editable install of the checkout stays out. `long`: about 12
minutes, run by `make test-long` (CI runs it).
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from packaging.requirements import Requirement

pytestmark = pytest.mark.long

REPO = Path(__file__).resolve().parents[2]
ABLATION = "emma_x w/o motion plan"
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


def _run(command: list[str], cwd: Path, env: dict[str, str], timeout: int = 900) -> str:
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)
    log = result.stdout + result.stderr
    assert result.returncode == 0, f"{' '.join(command[:3])} failed:\n{log[-3000:]}"
    return log


def _wheel(out: Path) -> Path:
    """The wheel of this working tree, built from a copy of it (so no stale `build/` joins it), offline:
    this environment's setuptools builds it."""
    ignore = shutil.ignore_patterns(".*", "build", "outputs", "*.egg-info", "__pycache__")
    source = shutil.copytree(REPO, out / "source", ignore=ignore)
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(out)]
    if _builds_offline():
        command.append("--no-build-isolation")
    _run([*command, str(source)], out, dict(os.environ))
    [wheel] = out.glob("lerobot_policy_emma-*.whl")
    return wheel


def _builds_offline() -> bool:
    """Whether this environment's setuptools meets `pyproject.toml`'s build requirement (else pip fetches
    one into an isolated build environment)."""
    requirement = Requirement(
        tomllib.loads((REPO / "pyproject.toml").read_text())["build-system"]["requires"][0]
    )
    try:
        return requirement.specifier.contains(importlib.metadata.version("setuptools"))
    except importlib.metadata.PackageNotFoundError:
        return False


def _fresh_venv(folder: Path, wheel: Path) -> Path:
    """A new venv with the wheel installed; its bin folder."""
    venv.create(folder, with_pip=True)
    purelib = sysconfig.get_path("purelib", vars={"base": str(folder), "platbase": str(folder)})
    Path(purelib, "dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    bin_dir = folder / "bin"
    _run([str(bin_dir / "python"), "-m", "pip", "install", "--quiet", "--no-deps", str(wheel)], folder, {})
    return bin_dir


def _user_env(bin_dir: Path, shared_dir: Path) -> dict[str, str]:
    """A user's shell: the fresh venv first on PATH, nothing of the checkout's environment on it."""
    keep = ("HOME", "LANG", "TMPDIR")
    env = {key: os.environ[key] for key in keep if key in os.environ}
    return env | {"PATH": f"{bin_dir}:/usr/bin:/bin", "HF_HUB_OFFLINE": "1", "EMMA_SHARED": str(shared_dir)}


def _sourced(env_sh: Path, env: dict[str, str]) -> dict[str, str]:
    """The variables `source <sim-dir>/env.sh` sets."""
    dump = _run(["bash", "-c", f"source {env_sh} && env -0"], env_sh.parent, env)
    pairs = (item.split("=", 1) for item in dump.split("\0") if "=" in item)
    return {key: value for key, value in pairs}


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


def test_the_installed_wheel_sets_up_the_sim_and_runs_the_study(sim_ready, shared_dir: Path, tmp_path: Path):
    wheel = _wheel(tmp_path / "dist")
    names = zipfile.ZipFile(wheel).namelist()
    assert "lerobot_emma/study/cli.py" in names and "lerobot_emma/setup/simulators.py" in names
    assert not [name for name in names if name.startswith(("tests/", "scripts/"))]
    bin_dir = _fresh_venv(tmp_path / "venv", wheel)
    user = tmp_path / "user"  # an empty folder: no checkout, no .sim
    user.mkdir()
    env = _user_env(bin_dir, shared_dir)
    where = _run(
        [str(bin_dir / "python"), "-c", "import lerobot_emma; print(lerobot_emma.__file__)"], user, env
    )
    assert where.strip().startswith(str(tmp_path / "venv"))  # the wheel's copy, not the checkout's

    setup = _run([str(bin_dir / "emma-sim-setup"), "--skip-libero"], user, env)  # the study needs no LIBERO
    assert "ManiSkill assets: " in setup and "renderer: " in setup
    env = _sourced(user / ".sim" / "env.sh", env)
    out = user / "study"
    log = _run([str(bin_dir / "emma-sim-study"), f"--out={out}", *FLAGS], user, env)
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
        assert (out / "seed1000" / "train" / variant / "checkpoints" / "last" / "pretrained_model").is_dir()
    assert 0.0 <= rows["emma_x", "train"]["parse_rate"] <= 1.0
    assert 0.0 <= rows["ecot", "train"]["parse_rate"] <= 1.0
    trained = out / "seed1000" / "train"  # the default training seed's folder
    ecot_config = trained / "ecot" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    assert json.loads(ecot_config.read_text())["cot_format"] == "ecot"
    ablated = trained / "emma_x_wo_motion_plan" / "checkpoints" / "last" / "pretrained_model"
    ablated = json.loads((ablated / "config.json").read_text())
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
    assert "| emma_x | 1000 | held-out | 0/1 (0%) |" in log
    assert "least likely target token" in log and "emma_x, seed 1000: min " in log
    [results] = (out / "results").iterdir()  # one setting; a cell per (variant, seed), references apart
    assert f"7 result cells in {results}" in log
    assert sorted(p.stem for p in results.glob("*.json")) == sorted(
        ["setting", "expert", "expert_MIN_MAX_256_bin_tokens", "emma_x_seed1000", "openvla_seed1000",
         "ecot_seed1000", "emma_x_wo_motion_plan_seed1000", "emma_x_background_seed1000"]
    )  # fmt: skip
    assert "| emma_x | train | 1000 | 0/1 | 0% | 0-0 | 0/1 (0%) | 0%-79% |" in log  # pooled, Wilson 0/1
    background = rows["emma_x background", "train"]  # emma_x's weights, evaluated with the flag
    assert background["weights"] == "emma_x" and set(background["successes"]) == {"0"}
    assert "action_accuracy" not in background and "emma_x's checkpoint with" in log

    rerun = _run([str(bin_dir / "emma-sim-study"), f"--out={out}", *FLAGS], user, env)
    assert "[demos]" in rerun and "exists: kept" in rerun
    assert rerun.count("checkpoint exists: kept") == 5  # the background row's emma_x once more
    assert "lerobot-eval on layouts" not in rerun

    more = _run(
        [str(bin_dir / "emma-sim-study"), f"--out={out}", *FLAGS, "--seeds=1000,2000", "--variants=openvla"],
        user,
        env,
    )
    assert (
        "[train] openvla, seed 2000: lerobot-train" in more
        and "openvla, seed 1000: checkpoint exists" in more
    )
    assert (results / "openvla_seed2000.json").exists() and "8 result cells in" in more
    assert "| openvla | train | 1000, 2000 | " in more and "| emma_x | train | 1000 | " in more  # all cells
