"""`emma-build-dataset` and `emma-merge-datasets`.

emma-build-dataset --data_dir=<RLDS folder> --root=outputs/datasets/bridge_emma
emma-build-dataset ... --num-shards=4 --shard-index=0     # one of four independent jobs
emma-build-dataset ... --resume=true                      # after an interruption
emma-merge-datasets --inputs='[<root>/shard-00000-of-00004, ...]' --output=<merged>
emma-build-dataset ... --executor=local --num_shards=8 --workers=2   # shards, merge (and push) in one go
emma-build-dataset ... --executor=slurm --num_shards=256 --slurm.partition=cpu   # the same as Slurm jobs
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma.convert.builder import BuildSummary, build, merge
from lerobot_emma.convert.config import BuildConfig
from lerobot_emma.convert.report import REPORT, read_report
from lerobot_emma.labels import segment_timeline
from lerobot_emma.schema import SEGMENT_INDEX
from lerobot_emma.utils.cli import parse_config, setup_console


def print_summary(summary: BuildSummary) -> None:
    print(f"\n{summary.converted} episodes converted, {len(summary.skipped)} skipped -> {summary.root}")
    for category, count in sorted(summary.by_reason.items()):
        print(f"  skipped {count:5d}  {category}")
    report = read_report(summary.root)
    for note, count in report.get("gripper_notes", {}).items():
        print(f"  gripper pixels ({count} episodes): {note}")
    for note, count in report.get("annotation_notes", {}).items():
        print(f"  annotation ({count} episodes): {note}")
    for note, count in report.get("objects_notes", {}).items():
        print(f"  visible objects ({count} episodes): {note}")
    for column, count in report.get("ecot_unknown_frames", {}).items():
        print(f"  {column}: unknown (ECoT's empty value) in {count} frames")
    for item in summary.skipped[:10]:
        print(f"    {item['reason']}")
    if len(summary.skipped) > 10:
        print(f"    ... {len(summary.skipped) - 10} more in {summary.root / REPORT}")


def print_episodes(root: Path, repo_id: str, show: int = 10) -> None:
    """Where the dataset is, and one line per episode: frames, segments (a character per frame), task."""
    dataset = LeRobotDataset(repo_id, root=root)
    table = dataset.hf_dataset.with_format("numpy")
    episodes, segments, task_index = table["episode_index"], table[SEGMENT_INDEX], table["task_index"]
    tasks = dict(zip(dataset.meta.tasks["task_index"], dataset.meta.tasks.index, strict=True))
    print(f"\ndataset: {root} ({dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames)")
    for episode in np.unique(episodes)[:show]:
        rows = np.flatnonzero(episodes == episode)
        print(
            f"  episode {episode:3d}: {len(rows):3d} frames, {segments[rows[-1]] + 1} segments  "
            f"{segment_timeline(segments[rows])}  {tasks[task_index[rows[0]]]!r}"
        )


def main(args: list[str] | None = None) -> int:
    """Exit status 1 when nothing could be converted, 2 when --data_dir is not a dataset folder."""
    setup_console()
    cfg = parse_config(BuildConfig, args, prog="emma-build-dataset")
    if cfg.executor:
        return run_executor(cfg)
    try:
        summary = build(cfg)
    except (FileNotFoundError, NotADirectoryError) as error:  # a wrong --data_dir or --root
        print(f"emma-build-dataset: {error}", file=sys.stderr)
        return 2
    print_summary(summary)
    if summary.converted:
        print_episodes(summary.root, cfg.repo_id, show=10)
    return 0 if summary.converted else 1


def run_executor(cfg: BuildConfig) -> int:
    """`--executor=local|slurm` (`lerobot_emma.convert.scale`): 0 once run (local) or submitted (slurm)."""
    try:
        from lerobot_emma.convert import scale
    except ModuleNotFoundError as error:
        print(
            f"emma-build-dataset: --executor needs datatrove ({error}): "
            "pip install -e '.[scale]' (or make install-test-extras)",
            file=sys.stderr,
        )
        return 2
    try:
        made = scale.run_pipeline(cfg)
    except FileExistsError as error:
        print(f"emma-build-dataset: {error}", file=sys.stderr)
        return 2
    except Exception as error:  # a task failed: its own log says why; the others' work is kept
        logs = scale.logging_root(cfg)
        print(
            f"emma-build-dataset: {error}\n  task logs: {logs}/*/logs; rerun the same command to redo "
            "only the unfinished tasks",
            file=sys.stderr,
        )
        return 1
    if cfg.executor == "slurm":
        for step, executor in made.items():
            print(f"{step}: Slurm job {executor.job_id}, logs in {executor.logging_dir.path}")
        print("rerun the same command to resubmit only the tasks that did not finish")
        return 0
    summary = BuildSummary(cfg.root, *_report_counts(cfg.root))
    print_summary(summary)
    if summary.converted:
        print_episodes(summary.root, cfg.repo_id, show=10)
    return 0 if summary.converted else 1


def _report_counts(root: Path) -> tuple[int, list[dict]]:
    report = read_report(root)
    return report["converted"], report["skipped_episodes"]


@dataclass
class MergeConfig:
    # Shard datasets written by emma-build-dataset, in the order their episodes should appear.
    inputs: list[Path] = field(default_factory=list)
    # Folder of the merged dataset.
    output: Path = Path("outputs/datasets/bridge_emma_merged")
    # Hub repository id of the merged dataset.
    repo_id: str = "local/bridge_emma"


def merge_main(args: list[str] | None = None) -> int:
    setup_console()
    cfg = parse_config(MergeConfig, args, prog="emma-merge-datasets")
    if not cfg.inputs:
        raise SystemExit("--inputs must list the shard datasets to merge")
    summary = merge(cfg.inputs, cfg.output, cfg.repo_id)
    print_summary(summary)
    return 0 if summary.converted else 1


if __name__ == "__main__":
    sys.exit(main())
