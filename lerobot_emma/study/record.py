"""Stage 1: the demos, through `emma-record-expert` as a user runs it, then replayed on the action grid.

The expert's waits are dropped (`--drop_noops`); the repeats start perturbed (`--start_offset`,
`--start_yaw`) with DART noise on the executed moves (`--action_noise`); segments are cut at the expert's
phases (`--segments phases`: HDBSCAN labels near-identical first frames "reach" on some layouts and "grasp"
on others, docs/simulation.md item 19). Frames are written as PNG, not video: training then sees exactly
the pixels the live env renders, where video compression would shift every pixel a little.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_emma.study.common import REPO_ID, Study
from lerobot_emma.study.grid import PolicyGrid


def record(study: Study) -> None:
    """The demos. With `--replay-actions grid` (the default) in two passes: `emma-record-expert` as a
    user runs it (into `demos_expert`), then the same recording again, in this process, whose frames
    are those of the kept actions replayed as the policy would send them (`PolicyGrid` of the first
    pass: its labels, hence its action statistics, hence its grid). A policy that predicts every
    demonstrated action exactly then reproduces the demonstration exactly, closed loop."""
    if (study.demos / "meta" / "info.json").exists():
        print(f"[demos] {study.demos} exists: kept")
        return
    on_grid = study.args.replay_actions == "grid"
    first = study.out / "demos_expert" if on_grid else study.demos
    if not (first / "meta" / "info.json").exists():
        print(f"[demos] recording {len(study.demo_seeds)} expert demos -> {first}")
        command = [*study.command("emma-record-expert"), *record_flags(study, first)]
        study.run(command, study.out / "logs" / "record.log")
    if not on_grid:
        return
    from lerobot_emma.envs.recorder import RecordConfig, record_expert
    from lerobot_emma.utils.cli import parse_config, setup_console

    setup_console()  # the builder's own progress bar, without the libraries' per-episode ones
    grid = PolicyGrid.from_dataset(first, study.args.n_action_bins, study.args.action_normalization)
    print(f"[demos] the same demos, their frames replayed as {grid} -> {study.demos}")
    cfg = parse_config(RecordConfig, record_flags(study, study.demos), prog="emma-sim-study")
    summary = record_expert(cfg, replay_action=grid)
    same_grid(first, study.demos, summary.skipped)


def record_flags(study: Study, root: Path) -> list[str]:
    """`emma-record-expert`'s flags for the study's demos written to `root`."""
    a = study.args
    return [
        f"--tasks=[{a.task}]",
        f"--seeds=[{','.join(map(str, study.demo_seeds))}]",
        "--drop_noops=true",
        f"--action_noise={a.action_noise}",
        f"--start_offset={a.start_offset}",
        f"--start_yaw={a.start_yaw}",
        f"--shared_starts={str(a.shared_starts).lower()}",
        f"--dataset.segments={a.segments}",
        f"--dataset.root={root}",
        f"--dataset.repo_id={REPO_ID}",
        "--dataset.use_videos=false",
        "--dataset.resume=true",
        "--dataset.annotator.move_reasoning=true",  # ECoT's MOVE REASONING, for the ecot variant
    ]


def same_grid(first: Path, second: Path, skipped: list) -> None:
    """Stop unless the two recordings' action statistics (hence the policy's grid) are the same: a
    replay on the grid that failed drops its episode, and with it maybe an extreme action."""
    from lerobot.datasets import LeRobotDataset

    a, b = (LeRobotDataset(REPO_ID, root=root).meta.stats["action"] for root in (first, second))
    if not all(np.array_equal(a[key], b[key]) for key in ("min", "max", "q01", "q99")):
        raise SystemExit(
            f"emma-sim-study: the demos replayed on the action grid ({second}) have other action statistics "
            f"than the recording that defines the grid ({first}); skipped on the grid: {skipped}. "
            "Use --replay-actions recorded, or other seeds."
        )
