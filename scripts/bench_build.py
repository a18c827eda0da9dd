"""Benchmark: the whole dataset builder vs LeRobot's writer alone on the same frames.

    python scripts/bench_build.py [--copies 4] [--size 256] [--tasks 4] [--no-record]

Input: the real BridgeV2 sample with its JPEGs re-encoded at Bridge's real 256 x 256 and the shard repeated
`--copies` times. "Writer alone" gets the already decoded, labelled frames and only runs LeRobotDataset
create / add_frame / save_episode / finalize with the same (default) video settings. Then the same build as
a datatrove pipeline (`--executor=local`: `--tasks` shard tasks, then the merge) with 1 and with 2 local
workers. Rewrites the `bench_build` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from benchlib import machine, publish
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from PIL import Image

from lerobot_emma import schema
from lerobot_emma.bridge import iter_records, iter_rlds_candidates
from lerobot_emma.bridge.tfrecord import Example, frame_record
from lerobot_emma.convert import BuildConfig, build
from lerobot_emma.convert.frames import camera_frames, episode_frames
from lerobot_emma.labels import label_trajectory
from lerobot_emma.utils.paths import bridge_rlds_sample_dir

GOAL = 0.25
CAMERAS = ("image_0", "image_1", "image_2", "image_3")


def _upscaled(record: bytes, size: int) -> bytes:
    example = Example()
    example.ParseFromString(record)
    for camera in CAMERAS:
        jpegs = example.features.feature[f"steps/observation/{camera}"].bytes_list.value
        for i, jpeg in enumerate(jpegs):
            out = io.BytesIO()
            Image.open(io.BytesIO(jpeg)).resize((size, size), Image.BICUBIC).save(out, "JPEG", quality=95)
            jpegs[i] = out.getvalue()
    return example.SerializeToString()


def make_input(target: Path, copies: int, size: int) -> int:
    """The sample at `size` px, its shard repeated `copies` times; returns the number of episodes."""
    source = bridge_rlds_sample_dir()
    records = [_upscaled(r, size) for r in iter_records(next(source.glob("*.tfrecord-*")))]
    blob = b"".join(frame_record(r) for r in records)
    target.mkdir(parents=True)
    for i in range(copies):
        (target / f"bridge_dataset-train.tfrecord-{i:05d}-of-{copies:05d}").write_bytes(blob)
    info = json.loads((source / "dataset_info.json").read_text())
    info["splits"] = [{"name": "train", "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                       "shardLengths": [str(len(records))] * copies}]  # fmt: skip
    (target / "dataset_info.json").write_text(json.dumps(info))
    return copies * len(records)


def read_and_label(data_dir: Path) -> tuple[float, list[list[dict]]]:
    """Time our read + decode + label + frame assembly; return the frames for the writer-only run."""
    start = time.perf_counter()
    episodes = []
    for candidate in iter_rlds_candidates(data_dir):
        episode = candidate.load(True)
        labels = label_trajectory(episode.states, episode.actions)
        episodes.append(episode_frames(episode, labels, camera_frames(episode, ("image_0",), None)))
    return time.perf_counter() - start, episodes


def write_only(episodes: list[list[dict]], root: Path) -> float:
    shapes = {"image_0": episodes[0][0]["observation.images.image_0"].shape[:2]}
    start = time.perf_counter()
    dataset = LeRobotDataset.create(
        "bench/writer", fps=schema.BRIDGE_FPS, features=schema.dataset_features(shapes, True), root=root,
        robot_type=schema.ROBOT_TYPE, use_videos=True,
    )  # fmt: skip
    for frames in episodes:
        for frame in frames:
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return time.perf_counter() - start


def pipeline_seconds(data_dir: Path, root: Path, tasks: int, workers: int) -> float:
    """Wall time of `emma-build-dataset --executor=local` (the `scale` extra) with `workers` processes."""
    from lerobot_emma.convert.scale import run_pipeline

    start = time.perf_counter()
    cfg = BuildConfig(data_dir=data_dir, root=root, executor="local", num_shards=tasks, workers=workers)
    run_pipeline(cfg)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--copies", type=int, default=4, help="times the 25-episode sample is repeated")
    parser.add_argument("--size", type=int, default=256, help="image size of the benchmark input")
    parser.add_argument("--tasks", type=int, default=4, help="shard tasks of the datatrove pipeline runs")
    parser.add_argument("--no-record", action="store_true", help="do not rewrite docs/benchmarks.md")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_build_"))
    try:
        num_episodes = make_input(work / "rlds", args.copies, args.size)
        ours_read, episodes = read_and_label(work / "rlds")
        frames = sum(len(e) for e in episodes)
        writer = write_only(episodes, work / "writer")
        start = time.perf_counter()
        build(BuildConfig(data_dir=work / "rlds", root=work / "ours", episodes_per_part=num_episodes))
        whole = time.perf_counter() - start
        workers = {n: pipeline_seconds(work / "rlds", work / f"pipeline{n}", args.tasks, n) for n in (1, 2)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    overhead = ours_read / writer
    lines = [
        "## Dataset builder (`scripts/bench_build.py`)",
        "",
        f"- date: {dt.date.today().isoformat()}; machine: {machine()}",
        f"- command: `{' '.join(['python', 'scripts/bench_build.py', *sys.argv[1:]])}`",
        f"- workload: the real BridgeV2 sample at {args.size}x{args.size} px, repeated {args.copies}x: "
        f"{num_episodes} episodes, {frames} frames, camera image_0, LeRobot's default video settings",
        "",
        "| stage | seconds | frames/s |",
        "|---|---|---|",
        *[
            f"| {stage} | {seconds:.2f} | {frames / seconds:,.0f} |"
            for stage, seconds in (
                ("LeRobot writer alone (create, add_frame, save_episode, finalize)", writer),
                ("ours: read TFRecord + decode JPEG + label + frame dicts", ours_read),
                ("ours: whole `build` (read, label, write parts, merge, finish, card)", whole),
                *(
                    (f"ours: `--executor=local --num_shards={args.tasks} --workers={n}` (shards, merge)", sec)
                    for n, sec in workers.items()
                ),
            )
        ],
        "",
        f"Read + label overhead = {overhead:.0%} of the writer's cost (goal <= {GOAL:.0%}: "
        f"{'met' if overhead <= GOAL else 'NOT met'}); whole builder / writer alone = {whole / writer:.2f}x.",
        f"datatrove pipeline, 2 workers vs 1: {workers[1] / workers[2]:.2f}x as fast "
        f"({os.cpu_count()} cores).",
    ]
    publish("\n".join(lines), "bench_build", record=not args.no_record)


if __name__ == "__main__":
    main()
