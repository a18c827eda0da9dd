"""Benchmark: `--policy.gradient_checkpointing` off vs on: the tiny training step's activations and time.

    python scripts/bench_checkpointing.py [--dataset outputs/sim_study/demos] [--steps 8] [--batch-size 8]
                                          [--no-record]

Per CoT format, both settings in this process on the same batches: the bytes autograd keeps for the
backward pass (counted with `torch.autograd.graph.saved_tensors_hooks`, exact, unlike RSS), and seconds
per forward + backward. Loss and gradients are the same either way (`tests/policy/
test_gradient_checkpointing.py`). Rewrites the `bench_checkpointing` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import time
from pathlib import Path

from benchlib import machine, publish


def measure(dataset, cot_format: str, checkpointing: bool, batches: list) -> tuple[float, float]:
    """(MiB kept for backward per step, s per forward + backward) over `batches` (raw, pre-collated)."""
    import torch
    from lerobot.policies.factory import make_policy

    from lerobot_emma.policy.configuration_emma import EmmaConfig
    from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors

    torch.manual_seed(0)
    config = EmmaConfig(
        backbone="tiny",
        device="cpu",
        dtype="float32",
        cot_format=cot_format,
        gradient_checkpointing=checkpointing,
    )
    policy = make_policy(config, ds_meta=dataset.meta).train()
    pre, _ = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    processed = [pre(batch) for batch in batches]
    saved = 0

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        nonlocal saved
        saved += tensor.numel() * tensor.element_size()
        return tensor

    policy.forward(processed[0])[0].backward()  # warm-up
    started = time.perf_counter()
    for batch in processed:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
            loss, _ = policy.forward(batch)
        loss.backward()
        policy.zero_grad()
    seconds = (time.perf_counter() - started) / len(processed)
    return saved / len(processed) / 2**20, seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="outputs/sim_study/demos")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    if not (Path(args.dataset) / "meta" / "info.json").exists():
        raise SystemExit(f"no dataset at {args.dataset}: run `make sim-study` first, or pass --dataset")

    import torch
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.collate import lerobot_collate_fn

    dataset = LeRobotDataset("local/bench", root=args.dataset)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
    size = args.batch_size
    batches = [
        lerobot_collate_fn([dataset[i] for i in order[k * size : (k + 1) * size]]) for k in range(args.steps)
    ]
    rows = []
    for cot_format in ("emma_x", "openvla"):
        (mib, s), (mib_c, s_c) = (measure(dataset, cot_format, flag, batches) for flag in (False, True))
        memory, time_ = f"{mib_c:.0f} ({mib_c / mib:.0%})", f"{s_c:.3f} ({s_c / s:.2f}x)"
        rows.append(f"| {cot_format} | {mib:.0f} | {memory} | {s:.3f} | {time_} |")
        print(rows[-1])
    section = "\n".join(
        [
            "## Gradient checkpointing (`scripts/bench_checkpointing.py`)",
            "",
            f"- date: {dt.date.today()}; machine: {machine()}",
            f"- command: `python scripts/bench_checkpointing.py --dataset {args.dataset} "
            f"--steps {args.steps} --batch-size {size}`",
            f"- workload: tiny backbone, float32, {args.steps} batches of {size} from `{args.dataset}`, the "
            "same batches for both settings; memory = bytes autograd keeps for the backward pass",
            "",
            "| format | kept for backward, off (MiB) | on | forward + backward, off (s) | on |",
            "|---|---|---|---|---|",
            *rows,
            "",
            "On the tiny model most of what is kept is the LM head's logits and the loss at the supervised "
            "positions, which checkpointing leaves alone. On the 7B the 32 decoder layers' activations "
            "dominate instead (each layer keeps many times its input); with checkpointing a layer keeps "
            "only its input, so the saving grows with depth and width.",
        ]
    )
    publish(section, "bench_checkpointing", record=not args.no_record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
