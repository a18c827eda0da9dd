"""Benchmark: the tiny `lerobot-train` step in samples/s and peak RSS, before and after issue 13's changes:
logits at every position with the C allocator as it is (before), materialised logits at the supervised
positions only, the chunked loss at the supervised positions that training uses, and that with freed
memory kept for reuse (`--policy.keep_freed_memory`, the default: after).

    python scripts/bench_train.py [--dataset outputs/sim_study/demos] [--steps 20] [--rounds 3]
                                  [--batch-size 8] [--formats emma_x openvla] [--no-record]

Each run of a (format, path) is a fresh child process (so its peak RSS is its own); the paths run in turn,
`--rounds` times, and the median is reported, as this shared 2-core machine's speed drifts by tens of
percent between minutes. A run times what
`lerobot-train` does per step: fetch and collate a batch (PNG frames, `num_workers=0`), the Emma
preprocessor, forward, backward, AdamW, after two warm-up steps. The first two replace
`EmmaPolicy._head_loss` by plain autograd ops on [N, V] logits: the head applied everywhere and the
supervised rows picked afterwards (the former full-logits loss), or applied to the supervised rows, then
`F.cross_entropy`; all give the same loss and gradients up to float rounding. Only the last keeps freed
memory (`lerobot_emma.policy.cpu_memory`), so the third against the fourth is the allocator's share. The
dataset defaults to the sim study's demos (`make sim-study` records them); any Emma dataset works. Rewrites
the `bench_train` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import multiprocessing
import resource
import time
from pathlib import Path

from benchlib import machine, publish

from lerobot_emma.model import head_loss

# path -> (how the LM head's loss is computed, whether freed memory is kept)
PATHS = {
    "everywhere": ("everywhere", False),
    "supervised": ("supervised", False),
    "chunked": ("chunked", False),
    "kept": ("chunked", True),
}
LABELS = {
    "everywhere": "before: logits everywhere",
    "supervised": "logits at the supervised rows",
    "chunked": "chunked loss at the supervised rows",
    "kept": "after: chunked loss, freed memory kept",
}


def materialised_head_loss(everywhere: bool):
    """`EmmaPolicy._head_loss` as plain autograd ops on the [N, V] logits."""
    import torch.nn.functional as F

    from lerobot_emma.model.head_loss import HeadLoss

    def head_loss(self, hidden, selected, targets, is_action):
        head = self.model.language_model.get_output_embeddings()
        logits = (head(hidden)[selected] if everywhere else head(hidden[selected])).float()  # [N, V]
        detached = logits.detach()
        return HeadLoss(
            F.cross_entropy(logits, targets, reduction="none"),
            detached.gather(1, targets[:, None])[:, 0] == detached.amax(-1),
            detached[is_action].argmax(-1),
        )

    return head_loss


def measure(dataset: str, cot_format: str, path: str, steps: int, batch_size: int, queue) -> None:
    """In a child process: seconds per step of the training loop and this process's peak RSS."""
    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_emma.policy.configuration_emma import EmmaConfig
    from lerobot_emma.policy.modeling_emma import EmmaPolicy
    from lerobot_emma.policy.processor_emma import INPUT_IDS, LABELS, make_emma_pre_post_processors

    head, keep_memory = PATHS[path]
    if head != "chunked":
        EmmaPolicy._head_loss = materialised_head_loss(everywhere=head == "everywhere")
    torch.manual_seed(0)
    data = LeRobotDataset("local/bench", root=dataset)
    config = EmmaConfig(
        backbone="tiny", device="cpu", dtype="float32", cot_format=cot_format, keep_freed_memory=keep_memory
    )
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


def head_memory_gib(batch: int, positions: int, bytes_per_logit: int, vocab: int = 32064) -> float:
    """The loss's activations for the 7B in bf16 training, kept for the backward pass, at `bytes_per_logit`:
    10 for the plain ops (the bf16 logits, their float32 copy and float32 log-softmax), 4 for the chunked
    loss (the float32 softmax only)."""
    return batch * positions * vocab * bytes_per_logit / 2**30


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="outputs/sim_study/demos")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3, help="runs of every path, interleaved; the median")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--formats", nargs="+", default=["emma_x", "openvla"])
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    if not (Path(args.dataset) / "meta" / "info.json").exists():
        raise SystemExit(f"no dataset at {args.dataset}: run `make sim-study` first, or pass --dataset")

    rows, results = [], {}
    for cot_format in args.formats:
        runs = {path: [] for path in PATHS}
        for round_ in range(args.rounds):  # interleaved, so a slow spell of the machine hits every path
            for path in PATHS:
                result = run_child(args.dataset, cot_format, path, args.steps, args.batch_size)
                runs[path].append(result)
                print(f"{cot_format:8s} round {round_ + 1} {path:10s} {result['s_per_step']:.3f} s/step")
        for path in PATHS:
            seconds = sorted(run["s_per_step"] for run in runs[path])
            median = seconds[len(seconds) // 2]
            peak = max(run["peak_mib"] for run in runs[path])
            rows.append(
                f"| {cot_format} | {LABELS[path]} | {median:.3f} ({seconds[0]:.3f}-{seconds[-1]:.3f}) | "
                f"{args.batch_size / median:.1f} | {peak:.0f} |"
            )
            results[cot_format, path] = median
        speedup = results[cot_format, "everywhere"] / results[cot_format, "kept"]
        rows.append(f"| {cot_format} | **speed-up, before -> after** | | **{speedup:.2f}x** | |")
        targets = [t for run in runs["kept"] for t in run["targets"]]
        results[cot_format, "targets"] = sum(targets) / len(targets)

    emma_targets = round(results.get(("emma_x", "targets"), 125.0))
    plain, chunked = head_memory_gib(16, emma_targets, 10), head_memory_gib(16, emma_targets, 4)
    section = "\n".join(
        [
            "## Training step (`scripts/bench_train.py`)",
            "",
            f"- date: {dt.date.today()}; machine: {machine()}",
            f"- command: `python scripts/bench_train.py --dataset {args.dataset} --steps {args.steps} "
            f"--rounds {args.rounds} --batch-size {args.batch_size}`",
            f"- workload: tiny backbone, float32, batch {args.batch_size} from `{args.dataset}` (PNG frames, "
            "`num_workers=0`); per step: fetch + collate, Emma preprocessor, forward, backward, AdamW; "
            f"mean of {args.steps} steps after 2 warm-up steps, each path in its own process; "
            f"{args.rounds} rounds of the paths in turn, the median (min-max) of the rounds",
            "",
            "| format | LM head's loss | s/step, median (min-max) | samples/s | peak RSS (MiB) |",
            "|---|---|---|---|---|",
            *rows,
            "",
            f"Emma-X targets: {emma_targets} supervised tokens per sample here. For the 7B (bf16, B=16, L "
            f"about 430 positions with the patches) the loss's activations kept for the backward pass are "
            f"{head_memory_gib(16, 430, 10):.2f} GiB with logits everywhere (bf16 logits, their float32 copy "
            f"and log-softmax), {plain:.2f} GiB at the supervised rows ({emma_targets} a row, Emma-X; "
            f"{head_memory_gib(16, 8, 10):.3f} GiB at OpenVLA's 8) and {chunked:.2f} GiB with the chunked "
            "loss (the float32 softmax of the supervised rows only); the logits are computed "
            f"{head_loss.CHUNK_BYTES / 2**20:.0f} MiB at a time.",
        ]
    )
    publish(section, "bench_train", record=not args.no_record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
