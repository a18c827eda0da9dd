"""`emma-sim-study`: the closed-loop study in the Bridge sim, expert demos -> `lerobot-train` per CoT format
-> `lerobot-eval` (the stages: `lerobot_emma.study`, also printed by `--help`).

    emma-sim-study                                   # = make sim-study (CPU, tiny backbone)
    emma-sim-study --ecot                            # + the ECoT baseline
    emma-sim-study --ablations                       # + the paper's three ablations
    emma-sim-study --refresh-variants                # + Emma-X with cheaper reasoning refreshes
    emma-sim-study --stale-reasoning                 # + Emma-X trained on stale reasoning, and the refreshes
    emma-sim-study --train-layouts 0-17 --eval-layouts 18-23
    emma-sim-study --backbone openvla/openvla-7b --lora-rank 32 --device cuda \\
        --dtype bfloat16 --batch-size 16 --lr 5e-4 --steps 10000     # a GPU run (not run on CPU machines)

Needs the simulator (`emma-sim-setup`; the study sources nothing itself: run it through `make sim-study` or
after `source .sim/env.sh`).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path

from lerobot_emma import study as stages
from lerobot_emma.study.common import SEGMENT_SOURCES, Study, layouts, seeds
from lerobot_emma.study.evaluate import evaluate
from lerobot_emma.study.open_loop import open_loop
from lerobot_emma.study.record import record
from lerobot_emma.study.references import references
from lerobot_emma.study.report import chart, table
from lerobot_emma.study.results import pooled, read_cells, setting_id, write_cell
from lerobot_emma.study.train import train
from lerobot_emma.study.variants import TRAINED, select, study_order
from lerobot_emma.utils.report import publish

STAGES = stages.__doc__


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="emma-sim-study",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=STAGES,
    )
    add = parser.add_argument
    add("--out", default="outputs/sim_study", help="folder of every stage's output (resumes from it)")
    add("--task", default="put_carrot_on_plate", help="simpler_bridge task")
    add("--train-layouts", default="0-23", help="layouts demonstrated and trained on, e.g. 0-17")
    add("--eval-layouts", default="", help="held-out layouts also evaluated, e.g. 18-23")
    add("--demos-per-layout", type=int, default=1, help="the first clean, the repeats perturbed (below)")
    add("--start-offset", type=float, default=0.0, help="the repeats start up to this far (m) off home")
    add("--start-yaw", type=float, default=0.0, help="... and turned by up to this (rad)")
    add(
        "--shared-starts",
        action="store_true",
        help="every layout's k-th repeat starts from the same perturbed pose (emma-record-expert "
        "--shared_starts), so that only the objects tell the layouts apart there",
    )
    add("--action-noise", type=float, default=0.0, help="DART noise std (m) on the repeats' moves")
    add(
        "--segments",
        default="phases",
        choices=list(SEGMENT_SOURCES),
        help="emma-record-expert --dataset.segments: the expert's phases, or HDBSCAN on the pose (the "
        "paper's, which cuts these short demos inconsistently; see docs/simulation.md)",
    )
    add(
        "--replay-actions",
        default="grid",
        choices=["grid", "recorded"],
        help="the demos' frames: the kept actions replayed as a policy on the action-token grid sends "
        "them (so exact predictions reproduce a demo closed loop), or as recorded",
    )
    add("--ecot", action="store_true", help="also train the ECoT baseline (not in the default study: time)")
    add("--ablations", action="store_true", help="also train the paper's three Emma-X ablations")
    add(
        "--refresh-variants",
        action="store_true",
        help="also evaluate the Emma-X checkpoint with the cheaper reasoning refresh modes (about 16 min)",
    )
    add(
        "--stale-reasoning",
        action="store_true",
        help="also train Emma-X on reasoning written for earlier frames (stale_reasoning_prob 0.5, up to "
        "30 steps back), without and with its age written as input, and evaluate them and the plain Emma-X "
        "with every-5-steps and background refresh at their defaults",
    )
    add("--variants", default="", help="comma-separated subset of the variants to run (default: all)")
    add("--steps", type=int, default=5000, help="lerobot-train steps per variant")
    add("--batch-size", type=int, default=8)
    add("--lr", type=float, default=1e-3, help="peak lr of the cosine schedule")
    add("--warmup-steps", type=int, default=100)
    add(
        "--action-input-noise-bins",
        type=int,
        default=8,
        help="--policy.action_input_noise_bins (0 = OpenVLA's recipe; see the study's diagnosis)",
    )
    add(
        "--focal-gamma",
        type=float,
        default=0.0,
        help="--policy.focal_gamma: token losses weighted by (1 - p) ** gamma (0 = plain cross-entropy)",
    )
    add("--num-workers", type=int, default=0, help="lerobot-train data workers (0: 2-core machines)")
    add(
        "--seeds",
        default="1000",
        help="training seeds, e.g. 1000,2000,3000: each (variant, seed) trains, is evaluated and writes its "
        "result cell (the demos are the same for all)",
    )
    add("--backbone", default="tiny", help="tiny, or a checkpoint such as openvla/openvla-7b")
    add("--tiny-layers", type=int, default=8, help="decoder layers of the tiny backbone (ignored otherwise)")
    add(
        "--tiny-patch-size",
        type=int,
        default=28,
        help="patch size of the tiny backbone's ViTs: 28 (64 image tokens) or 14 (256, as OpenVLA's towers)",
    )
    add("--lora-rank", type=int, default=0, help="internal LoRA rank (OpenVLA: 32); 0 = full fine-tuning")
    add("--device", default="cpu")
    add("--dtype", default="float32")
    add("--n-action-bins", type=int, default=256)
    add(
        "--action-normalization",
        default="MIN_MAX",
        choices=["MIN_MAX", "QUANTILES"],
        help="how actions are scaled to [-1, 1] before binning. QUANTILES is OpenVLA's q01/q99, which "
        "clips the expert's fastest moves (see the diagnosis in docs/benchmarks.md)",
    )
    add("--eval-batch-size", type=int, default=8, help="lerobot-eval --eval.batch_size")
    add(
        "--eval-workers",
        type=int,
        default=1,
        help="lerobot-eval processes at once, each on a share of the layouts",
    )
    add(
        "--eval-device",
        default="",
        help="lerobot-eval --policy.device (default: --device), e.g. cpu beside a GPU",
    )
    add("--episode-length", type=int, default=0, help="eval step limit; 0 = the task's (60)")
    add("--max-new-tokens", type=int, default=0, help="eval generation budget; 0 = the policy's (512)")
    add("--record", action="store_true", help="write the table to <docs>/benchmarks.md and the chart PNG")
    add("--docs", type=Path, default=Path("docs"), help="folder of --record's benchmarks.md and img/")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from lerobot_emma.envs.maniskill_bridge import SimSetupError, check_sim_setup

    try:
        check_sim_setup()
    except SimSetupError as error:
        print(f"emma-sim-study: {error}", file=sys.stderr)
        return 1
    train_ids, held_out = layouts(args.train_layouts), layouts(args.eval_layouts)
    layout_sets = {"train": train_ids, **({"held-out": held_out} if held_out else {})}
    name = setting_id(args)
    results = (args.docs if args.record else Path(args.out)) / "results" / name
    rows = []
    for cell in cells(args, layout_sets):  # each written as soon as it is measured
        write_cell(results, cell, args)
        rows += cell["rows"]
    (Path(args.out) / "study.json").write_text(
        json.dumps({"args": vars(args), "rows": rows}, indent=2, default=str)
    )
    kept = sorted(read_cells(results, args), key=study_order)  # this run's and earlier ones' alike
    print(f"{len(kept)} result cells in {results}")
    summary = pooled(kept)
    section = table(args, [row for cell in kept for row in cell["rows"]], layout_sets, summary)
    publish(section, f"sim_study_{name}", record=args.record, doc=args.docs / "benchmarks.md")
    if args.record:
        image = args.docs / "img" / f"sim_study_{name}.png"
        chart(summary, image)
        print(f"chart: {image}")
    return 0


def cells(args: argparse.Namespace, layout_sets: dict[str, list[int]]) -> Iterator[dict]:
    """The study's cells in the order they are measured: the references (seed None: no training), then
    per training seed every trained variant and every inference-only one; each with a row per layout set."""
    variants, inference = select(args)
    train_seeds = seeds(args.seeds)
    first = Study(args, train_seeds[0])  # the demos and the references are the same for every seed
    record(first)
    found = {set_name: references(first, ids) for set_name, ids in layout_sets.items()}
    for name in next(iter(found.values())):
        rows = [{"variant": name, "layouts": s, "successes": by_name[name]} for s, by_name in found.items()]
        yield {"variant": name, "seed": None, "rows": rows}
    for seed in train_seeds:
        study = Study(args, seed)
        for variant, flags in variants.items():
            fields = {"variant": variant, "seed": seed, "train_s": train(study, variant, flags)}
            fields |= open_loop(study, variant)
            rows = [
                {**fields, "layouts": s, **evaluate(study, variant, ids)} for s, ids in layout_sets.items()
            ]
            yield {"variant": variant, "seed": seed, "rows": rows}
        for variant, (weights, flags) in inference.items():
            train(study, weights, TRAINED[weights])  # kept when it exists
            fields = {"variant": variant, "seed": seed, "weights": weights}
            rows = [
                {**fields, "layouts": s, **evaluate(study, variant, ids, weights, flags)}
                for s, ids in layout_sets.items()
            ]
            yield {"variant": variant, "seed": seed, "rows": rows}


if __name__ == "__main__":
    sys.exit(main())
