"""`emma-label`: segment BridgeV2 RLDS episodes and write their look-ahead targets and motion plans.

    emma-label --data_dir=<folder with dataset_info.json> --out=outputs/labels/labels.jsonl
    emma-label --config_path=configs/label/emma_x_release.yaml

Writes one JSON line per episode (atomically: a partial run never leaves a half-written file), prints a
per-episode timeline for a few episodes and segment statistics next to the paper's.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_emma.bridge import iter_rlds_candidates
from lerobot_emma.episode import Episode
from lerobot_emma.labels.gripper import binarize_gripper
from lerobot_emma.labels.segmentation import PRESETS, SegmentationConfig, segment_timeline
from lerobot_emma.labels.trajectory import LabelConfig, LabelResult, TrajectoryLabels, iter_label_trajectories
from lerobot_emma.utils.cli import parse_config
from lerobot_emma.utils.files import write_text_atomically
from lerobot_emma.utils.paths import bridge_rlds_sample_dir

PAPER_FRAMES_PER_SEGMENT = 5.5
PAPER_SEGMENTS_PER_TRAJECTORY = 6.9


@dataclass
class LabelJobConfig:
    # RLDS/TFDS folder holding dataset_info.json and the shards; default: the shared BridgeV2 sample.
    data_dir: Path | None = None
    # Split to read (the shared sample ships `train` only).
    split: str = "train"
    # Segmentation preset: `paper` (HDBSCAN + gripper breakpoints) or `emma_x_release` (the release code).
    preset: str = "paper"
    # Motion-plan wording: `emma_x` (release `describe_move`) or `paper` (Appendix E).
    motion_style: str = "emma_x"
    # Output JSON Lines file, one line per labelled episode.
    out: Path = Path("outputs/labels/labels.jsonl")
    # Worker processes for labelling.
    workers: int = 2
    # Label only the first N episodes (None = all).
    limit: int | None = None
    # Print the segment timeline of this many episodes.
    show: int = 6


def _episode_record(episode: Episode, labels: TrajectoryLabels) -> dict:
    return {
        "key": episode.key,
        "source": episode.source,
        "episode_id": episode.episode_id,
        "instruction": episode.instruction,
        "num_frames": len(episode),
        "segment_ids": labels.segment_ids.tolist(),
        "lookahead": labels.lookahead.tolist(),
        "motion_plans": labels.motion_plans,
    }


def _open_closed(binary: np.ndarray) -> str:
    return "".join("o" if g else "c" for g in binary)


def _timeline(episode: Episode, labels: TrajectoryLabels, segmentation: SegmentationConfig) -> str:
    """Segment ids next to the binarised gripper command and state, as one character per frame."""
    segments = segment_timeline(labels.segment_ids)
    command = _open_closed(binarize_gripper(episode.actions[:, 6]))
    state = _open_closed(
        binarize_gripper(
            episode.states[:, 6], segmentation.gripper_closed_below, segmentation.gripper_open_above
        )
    )
    return (
        f"{episode.instruction!r} ({len(episode)} frames, {labels.num_segments} segments)\n"
        f"    segment   {segments}\n    command   {command}   gripper action (o = open, c = closed)\n"
        f"    state     {state}   gripper state\n"
        f"    frame 0 -> {labels.lookahead[0]}: {labels.motion_plans[0]}"
    )


def _read_episodes(cfg: LabelJobConfig, episodes: list[Episode], problems: list[str]) -> Iterator[tuple]:
    """Stream (states, actions) while keeping each Episode; an unreadable episode is recorded and skipped."""
    for candidate in iter_rlds_candidates(cfg.data_dir or bridge_rlds_sample_dir(), cfg.split):
        if cfg.limit is not None and len(episodes) >= cfg.limit:
            return
        try:
            episode = candidate.load(False)
        except (ValueError, OSError) as error:
            problems.append(f"skipped {candidate.where}: {error}")
            continue
        episodes.append(episode)
        yield episode.states, episode.actions


def run(cfg: LabelJobConfig) -> int:
    """Label the episodes and write the JSONL; returns the process exit code."""
    if cfg.preset not in PRESETS:
        raise SystemExit(f"--preset must be one of {sorted(PRESETS)}, got {cfg.preset!r}")
    data_dir = cfg.data_dir or bridge_rlds_sample_dir()
    if not (Path(data_dir) / "dataset_info.json").is_file():
        raise SystemExit(
            f"no dataset_info.json in {data_dir}: pass --data_dir=<RLDS folder> or set EMMA_SHARED to the "
            "folder holding data/bridge_rlds_sample"
        )
    config = LabelConfig.preset(cfg.preset, motion_style=cfg.motion_style)  # type: ignore[arg-type]
    episodes: list[Episode] = []
    problems: list[str] = []
    results: list[LabelResult] = list(
        iter_label_trajectories(_read_episodes(cfg, episodes, problems), config, workers=cfg.workers)
    )
    lines, counts = [], []
    for result, episode in zip(results, episodes, strict=True):
        if result.labels is None:
            problems.append(f"skipped {episode.key}: {result.error}")
            continue
        lines.append(json.dumps(_episode_record(episode, result.labels)))
        counts.append((len(episode), result.labels.num_segments))
        if len(counts) <= cfg.show:
            print(_timeline(episode, result.labels, config.segmentation))
    write_text_atomically(cfg.out, "".join(line + "\n" for line in lines))
    _print_summary(counts, problems, cfg)
    return 1 if problems else 0


def _print_summary(counts: list[tuple[int, int]], problems: list[str], cfg: LabelJobConfig) -> None:
    for problem in problems:
        print(f"WARNING {problem}", file=sys.stderr)
    if not counts:
        print(f"no episode labelled; wrote an empty {cfg.out}")
        return
    frames, segments = np.array(counts).T
    print(
        f"\nlabelled {len(counts)} episodes ({len(problems)} problems), preset {cfg.preset!r} -> {cfg.out}\n"
        f"  frames/trajectory {frames.mean():.1f}, segments/trajectory {segments.mean():.2f} "
        f"(paper {PAPER_SEGMENTS_PER_TRAJECTORY}), frames/segment {frames.sum() / segments.sum():.2f} "
        f"(paper {PAPER_FRAMES_PER_SEGMENT})"
    )


def main(args: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING)
    return run(parse_config(LabelJobConfig, args, prog="emma-label"))


if __name__ == "__main__":
    sys.exit(main())
