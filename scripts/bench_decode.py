"""Benchmark: LeRobot's video decoders on one of our datasets, torchcodec (LeRobot's default) vs pyav.

    python scripts/bench_decode.py [--dataset outputs/datasets/bridge_sample_emma] [--no-record]

Reads every frame of the dataset through `LeRobotDataset.__getitem__` (what `lerobot-train` does), once
in episode order and once shuffled (training's access pattern), with each `video_backend` in the same
process, and reports frames/s and the ratio torchcodec / pyav. `make demo` builds the default dataset.
Rewrites the `bench_decode` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import random
import time

from benchlib import machine, publish

BACKENDS = ("pyav", "torchcodec")


def frames_per_second(dataset, order: list[int]) -> float:
    for index in order[:3]:  # warm-up: open the files, fill the decoder caches
        dataset[index]
    started = time.perf_counter()
    for index in order:
        dataset[index]
    return len(order) / (time.perf_counter() - started)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="outputs/datasets/bridge_sample_emma", help="dataset folder")
    parser.add_argument("--no-record", action="store_true", help="print only; leave docs/benchmarks.md")
    args = parser.parse_args()

    import torch
    from lerobot.datasets import LeRobotDataset

    torch.set_num_threads(1)  # a data-loader worker's budget
    meta = LeRobotDataset(f"local/{args.dataset}", root=args.dataset).meta
    if not meta.video_keys:
        raise SystemExit(f"{args.dataset} stores its images as frames, not videos: nothing to decode")
    orders = {"in order": list(range(meta.total_frames))}
    orders["shuffled"] = random.Random(0).sample(orders["in order"], k=meta.total_frames)
    rates = {}
    for backend in BACKENDS:
        dataset = LeRobotDataset(f"local/{args.dataset}", root=args.dataset, video_backend=backend)
        for name, order in orders.items():
            rates[backend, name] = frames_per_second(dataset, order)
    shape = tuple(LeRobotDataset(f"local/{args.dataset}", root=args.dataset)[0][meta.video_keys[0]].shape)
    rows = "\n".join(
        f"| {name} | {rates['pyav', name]:.0f} | {rates['torchcodec', name]:.0f} "
        f"| {rates['torchcodec', name] / rates['pyav', name]:.2f}x |"
        for name in orders
    )
    section = (
        "## Video decoding: torchcodec vs pyav (`scripts/bench_decode.py`)\n\n"
        f"- {dt.date.today()}, {machine()}, torchcodec {importlib.metadata.version('torchcodec')}, "
        f"av {importlib.metadata.version('av')}, one torch thread\n"
        f"- `{args.dataset}`: {meta.total_episodes} episodes, {meta.total_frames} frames of "
        f"{len(meta.video_keys)} camera(s), {shape} per frame, read through `LeRobotDataset.__getitem__`\n\n"
        "| access | pyav (frames/s) | torchcodec (frames/s) | torchcodec / pyav |\n|---|---|---|---|\n"
        f"{rows}\n"
    )
    publish(section, "bench_decode", record=not args.no_record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
