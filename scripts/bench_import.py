"""Benchmark: importing the Emma-X-GCOT release at its real size (`--annotations.*`).

    python scripts/bench_import.py [--samples 1429426] [--trajectories 43566] [--shards 4] [--no-record]

Writes, once, a synthetic `second_version.json` of the release's size into `outputs/bench_import/` (the
`aug_multiple_policy` layout of `../shared/reference/emma_x.md` §6: a sample per frame, the policy up to
the next segment), then, each in a fresh process, as the builder does: indexes it (streaming, into SQLite)
and looks its trajectories up from `--shards` shard tasks (2 at a time on these 2 cores), each splitting
its samples into our fields. A tenth-size file is indexed too, to show the index build's peak RSS does not
grow with the file. Rewrites the `bench_import` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from benchlib import machine, publish

from lerobot_emma.annotate.release import emma_x
from lerobot_emma.annotate.release.index import ReleaseIndex, ensure_index

OUT = Path(__file__).resolve().parent.parent / "outputs" / "bench_import"
BRIDGE_TRAJECTORIES = 60_064  # all of BridgeV2 (the labelling benchmark's count)
RELEASE_SAMPLES, RELEASE_TRAJECTORIES = 1_429_426, 43_566  # aug_multiple_policy (emma_x.md §6)
SEGMENT = 8  # frames per synthetic segment
USER = (
    "What action should the robot take to achieve the instruction\nINSTRUCTION: \n"
    "put the spoon in the pot\nCURRENT GRIPPER: [{x}, {y}]\n"
)


def _file_path(number: int) -> str:
    return f"/nfs/kun2/datasets/bridge/raw/run{number}/out.npy"


def _trajectory_samples(rng: np.random.Generator, number: int, frames: int) -> list[dict]:
    """The `aug_multiple_policy` samples of one synthetic trajectory (frames 0..frames-1)."""
    actions = rng.uniform(-1, 1, (frames + 1, 7))
    samples = []
    for i in range(frames):
        target = min((i // SEGMENT + 1) * SEGMENT, frames)
        samples.append(
            {
                "current_image_path": f"{_file_path(number)}|{number}/im_{i}.jpg",
                "user": USER.format(x=60 + i, y=180 - i),
                "assistant_reason_level": "REASONING: The spoon is to the right of the pot, so the arm "
                "must reach it first.\nSUBTASK: Reach the spoon.\n",
                "assistant_position_level": f"NEXT GRIPPER: [{60 + target}, {180 - target}]\n",
                "assistant_movement_level": "MOVEMENT:\nmove forward 12 steps; move left 3 steps; move "
                "downward 20 steps; roll upward 1 steps; pitch downward 2 steps; yaw clockwise 4 steps; "
                "open gripper;\n",
                "assistant_action_policy": actions[i:target].tolist(),
                "delta_full_state": actions[target].tolist(),
                "delta_full_state_norm": actions[target].tolist(),
            }
        )
    return samples


def write_release(path: Path, samples: int, trajectories: int) -> Path:
    """A release-format file of `samples` samples over `trajectories` trajectories (reused if present)."""
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    rng = np.random.default_rng(0)
    base, extra = divmod(samples, trajectories)
    started = time.perf_counter()
    with open(partial, "w") as out:
        out.write("[")
        for number in range(trajectories):
            chunk = _trajectory_samples(rng, number, base + (number < extra))
            text = ", ".join(json.dumps(sample, indent=4) for sample in chunk)
            out.write(("" if number == 0 else ", ") + text)
        out.write("]")
    os.replace(partial, path)
    print(f"wrote {path} ({path.stat().st_size / 2**30:.2f} GiB) in {time.perf_counter() - started:.0f} s")
    return path


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _index_task(arguments: tuple[str, str]) -> tuple[float, float, float, str]:
    """Build one index: (seconds, peak RSS before and after, in MiB; the index's path)."""
    source, index_dir = arguments
    before, started = _peak_rss_mib(), time.perf_counter()
    path = ensure_index(Path(source), "emma_x", emma_x.read_samples, Path(index_dir))
    return time.perf_counter() - started, before, _peak_rss_mib(), str(path)


def _shard_task(arguments: tuple[str, int, int, int]) -> tuple[float, float, float, int]:
    """One shard task's lookups: every trajectory `k` with `k % shards == rank`, split into fields
    (seconds, peak RSS before and after, samples)."""
    index_path, rank, shards, trajectories = arguments
    before = _peak_rss_mib()
    index = ReleaseIndex(Path(index_path))
    started, count = time.perf_counter(), 0
    for number in range(rank, trajectories, shards):
        records = index.records(f"{_file_path(number)}|{number}")
        count += sum(1 for frame in sorted(records) if emma_x.split_sample(frame, records[frame]).renders)
    return time.perf_counter() - started, before, _peak_rss_mib(), count


def _in_fresh_process(function, arguments: list, processes: int = 1) -> list:
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes, maxtasksperchild=1) as pool:
        return pool.map(function, arguments)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--samples", type=int, default=RELEASE_SAMPLES, help="the release's per-frame samples"
    )
    parser.add_argument(
        "--trajectories", type=int, default=RELEASE_TRAJECTORIES, help="the release's trajectories"
    )
    parser.add_argument("--shards", type=int, default=4, help="shard tasks looking trajectories up")
    parser.add_argument(
        "--no-record", action="store_true", help="print only, do not rewrite docs/benchmarks.md"
    )
    args = parser.parse_args()
    tenth, full = (
        write_release(OUT / f"{samples}-{trajectories}" / emma_x.FILE_NAME, samples, trajectories)
        for samples, trajectories in (
            (args.samples // 10, args.trajectories // 10),
            (args.samples, args.trajectories),
        )
    )
    rows = []
    for name, source in (("tenth", tenth), ("full", full)):
        index_dir = source.parent / "index"
        for stale in index_dir.glob("*.sqlite"):
            stale.unlink()  # measure a build, not a reuse
        [(seconds, before, after, index)] = _in_fresh_process(_index_task, [(str(source), str(index_dir))])
        rows.append((name, source, seconds, before, after, Path(index)))
        print(f"indexed {name}: {seconds:.1f} s, peak RSS {before:.0f} -> {after:.0f} MiB")
    index_seconds, full_index = rows[-1][2], rows[-1][-1]
    tasks = [(str(full_index), rank, args.shards, args.trajectories) for rank in range(args.shards)]
    started = time.perf_counter()
    shards = _in_fresh_process(_shard_task, tasks, processes=min(2, args.shards))
    lookup_wall = time.perf_counter() - started
    looked_up = sum(shard[-1] for shard in shards)
    assert looked_up == args.samples, f"looked up {looked_up} of {args.samples} samples"
    total_minutes = (index_seconds + lookup_wall) / 60
    command = " ".join(["python scripts/bench_import.py", *sys.argv[1:]])
    table = [
        "| step | samples | file | wall | samples/s | peak RSS: imports -> end | growth |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, source, seconds, before, after, index in rows:
        count = args.samples if name == "full" else args.samples // 10
        table.append(
            f"| index build ({name} file; index {index.stat().st_size / 2**30:.2f} GiB) | {count:,} | "
            f"{source.stat().st_size / 2**30:.2f} GiB | {seconds:.1f} s | {count / seconds:,.0f} | "
            f"{before:.0f} -> {after:.0f} MiB | {after - before:.0f} MiB |"
        )
    for rank, (seconds, before, after, count) in enumerate(shards):
        table.append(
            f"| shard task {rank} of {args.shards}: lookup + split | {count:,} | - | {seconds:.1f} s | "
            f"{count / seconds:,.0f} | {before:.0f} -> {after:.0f} MiB | {after - before:.0f} MiB |"
        )
    growth = [after - before for _, _, _, before, after, _ in rows]
    section = "\n".join(
        [
            "## Importing the Emma-X-GCOT release (`scripts/bench_import.py`)",
            "",
            f"{dt.date.today()}, {machine()}; `{command}`.",
            f"A synthetic `aug_multiple_policy` file of the release's size ({args.samples:,} samples over "
            f"{args.trajectories:,} trajectories, written once into `outputs/bench_import/`), indexed by a "
            "fresh process as the builder's first shard task does, then looked up by "
            f"{args.shards} shard tasks, 2 at a time, each a fresh process that reads its trajectories' "
            "samples and splits them into our fields.",
            "",
            *table,
            "",
            f"The index build's memory grows by {growth[0]:.0f} MiB for a tenth of the file and "
            f"{growth[1]:.0f} MiB for the whole of it (the imports, torch's included, are the rest). Index "
            f"plus lookups: {total_minutes:.1f} min for the release's {args.trajectories:,} trajectories. "
            f"Annotating them afresh takes a VLM request with images per trajectory: {args.trajectories:,} "
            f"requests, {args.trajectories / 600 / 60:.1f} h at 600 requests a minute (a vLLM server sized "
            f"as in docs/dataset.md), {args.trajectories / 60 / 60:.1f} h at 60, "
            f"{args.trajectories / 15 / 60 / 24:.1f} days at a 15-a-minute API quota (rates assumed, not "
            "measured), plus retries, and its text is not what the released checkpoints learned. The "
            "builder's reading, decoding and writing cost the same either way. Of BridgeV2's "
            f"{BRIDGE_TRAJECTORIES:,} trajectories the release annotates {RELEASE_TRAJECTORIES:,}; the "
            "others are annotated by `--annotator.*` (or skipped with `--skip_unreleased=true`).",
        ]
    )
    publish(section, "bench_import", record=not args.no_record)


if __name__ == "__main__":
    main()
