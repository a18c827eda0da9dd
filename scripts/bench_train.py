"""Benchmark: the tiny `lerobot-train` step, LM-head logits at every position (before) vs at the supervised
positions only (after), in samples/s and peak RSS.

    python scripts/bench_train.py [--dataset outputs/sim_study/demos] [--steps 12] [--batch-size 8]
                                  [--formats emma_x openvla] [--no-record]

Each (format, path) runs in a fresh child process (so its peak RSS is its own) and times what
`lerobot-train` does per step: fetch and collate a batch (PNG frames, `num_workers=0`), the Emma
preprocessor, forward, backward, AdamW, after two warm-up steps. "before" is `OpenVLAModel.logits_at`
with the head applied everywhere and the supervised rows picked afterwards: the cost of the former
full-logits loss, with the same result. The dataset defaults to the sim study's demos (`make sim-study`
records them); any Emma dataset works. Rewrites the `bench_train` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import multiprocessing
import resource
import time
from pathlib import Path

from benchlib import machine, publish

PATHS = ("before", "after")


def full_head_logits_at(self, input_ids, pixel_values, attention_mask, selected):
    """The former cost: logits [B, L + 256, V] at every position, then the supervised rows."""
    hidden = self.hidden_states(input_ids, pixel_values, attention_mask)
    return self.language_model.get_output_embeddings()(hidden)[selected]


def measure(dataset: str, cot_format: str, path: str, steps: int, batch_size: int, queue) -> None:
    """In a child process: seconds per step of the training loop and this process's peak RSS."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_emma.configuration_emma import EmmaConfig
    from lerobot_emma.model.modeling import OpenVLAModel
    from lerobot_emma.processor_emma import INPUT_IDS, LABELS, make_emma_pre_post_processors

    if path == "before":
        OpenVLAModel.logits_at = full_head_logits_at
    torch.manual_seed(0)
    data = LeRobotDataset("local/bench", root=dataset)
    config = EmmaConfig(backbone="tiny", device="cpu", dtype="float32", cot_format=cot_format)
    policy = make_policy(config, ds_meta=data.meta)
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=data.meta.stats)
    loader = torch.utils.data.DataLoader(
        data, batch_size=batch_size, shuffle=True, collate_fn=lerobot_collate_fn, num_workers=0
    )
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    batches = iter(loader)
    lengths, targets, started = [], [], 0.0
    for step in range(steps + 2):
        if step == 2:
            started = time.perf_counter()
        batch = pre(next(batches))
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        lengths.append(batch[INPUT_IDS].shape[1])
        targets.append(float((batch[LABELS] != -100).sum()) / batch_size)
    seconds = (time.perf_counter() - started) / steps
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put({"s_per_step": seconds, "peak_mib": peak_mib, "length": max(lengths), "targets": targets})


def run_child(*args) -> dict:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=measure, args=(*args, queue))
    process.start()
    result = queue.get()
    process.join()
    return result


def head_memory_gib(batch: int, positions: int, vocab: int = 32064) -> float:
    """Logits activations of the loss for the 7B in bf16 training: the bf16 logits, their float32 copy
    and float32 log-softmax, kept for the backward pass."""
    return batch * positions * vocab * (2 + 4 + 4) / 2**30


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="outputs/sim_study/demos")
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--formats", nargs="+", default=["emma_x", "openvla"])
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    if not (Path(args.dataset) / "meta" / "info.json").exists():
        raise SystemExit(f"no dataset at {args.dataset}: run `make sim-study` first, or pass --dataset")

    rows, results = [], {}
    for cot_format in args.formats:
        for path in PATHS:
            result = run_child(args.dataset, cot_format, path, args.steps, args.batch_size)
            results[cot_format, path] = result
            print(f"{cot_format:8s} {path:6s} {args.batch_size / result['s_per_step']:.1f} samples/s")
        before, after = results[cot_format, "before"], results[cot_format, "after"]
        targets = sum(after["targets"]) / len(after["targets"])
        for path, result in (("before (logits everywhere)", before), ("after (supervised only)", after)):
            rows.append(
                f"| {cot_format} | {path} | {result['s_per_step']:.3f} | "
                f"{args.batch_size / result['s_per_step']:.1f} | {result['peak_mib']:.0f} |"
            )
        speedup = before["s_per_step"] / after["s_per_step"]
        rows.append(f"| {cot_format} | **speed-up** | | **{speedup:.2f}x** | |")
        results[cot_format, "targets"] = targets

    emma_targets = results.get(("emma_x", "targets"), 125.0)
    full, sparse = head_memory_gib(16, 430), head_memory_gib(16, round(emma_targets))
    section = "\n".join(
        [
            "## Training step (`scripts/bench_train.py`)",
            "",
            f"- date: {dt.date.today()}; machine: {machine()}",
            f"- command: `python scripts/bench_train.py --steps {args.steps} --batch-size {args.batch_size}`",
            f"- workload: tiny backbone, float32, batch {args.batch_size} from `{args.dataset}` (PNG frames, "
            "`num_workers=0`); per step: fetch + collate, Emma preprocessor, forward, backward, AdamW; "
            f"mean of {args.steps} steps after 2 warm-up steps, each path in its own process",
            "",
            "| format | LM head | s/step | samples/s | peak RSS (MiB) |",
            "|---|---|---|---|---|",
            *rows,
            "",
            f"Emma-X targets: {emma_targets:.0f} supervised tokens per sample here. For the 7B (bf16, B=16, "
            f"L about 430 positions with the patches) the loss's logits activations (bf16 logits, their "
            f"float32 copy and log-softmax) shrink from {full:.2f} GiB to {sparse:.2f} GiB at "
            f"{emma_targets:.0f} targets per row (Emma-X), and to {head_memory_gib(16, 8):.3f} GiB at 8 "
            "(OpenVLA's 7 actions + EOS); their gradients in the backward pass shrink alike.",
        ]
    )
    publish(section, "bench_train", record=not args.no_record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
