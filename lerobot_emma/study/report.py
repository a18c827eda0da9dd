"""Stage 6: the report, the docs/benchmarks.md section (the pooled table over seeds, a row per result cell,
the diagnoses) and the bar chart, from every kept result cell of the setting."""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import textwrap
from pathlib import Path

from lerobot_emma.study.common import SEGMENT_SOURCES, layouts_label
from lerobot_emma.study.results import changed, setting_id
from lerobot_emma.study.variants import INFERENCE
from lerobot_emma.utils.report import machine


def table(
    args: argparse.Namespace, rows: list[dict], layout_sets: dict[str, list[int]], summary: list[dict]
) -> str:
    """The docs/benchmarks.md section: the pooled table (`results.pooled`), then a row per cell and layout
    set with the diagnoses beside it. `rows`: every kept cell's rows, of this run and earlier ones."""
    sets = ", ".join(f"{name} {layouts_label(ids)}" for name, ids in layout_sets.items())
    seeds_label = ", ".join(str(s) for s in sorted({r["seed"] for r in rows if r.get("seed") is not None}))
    layers = (
        f" with {args.tiny_layers} decoder layers and {args.tiny_patch_size}-px patches"
        if args.backbone == "tiny"
        else ""
    )
    flags = " ".join(
        f"--{key.replace('_', '-')}" + ("" if value is True else f" {value}")
        for key, value in changed(args).items()
        if key != "task"
    )
    lines = [
        f"## Closed-loop study in the Bridge sim (`emma-sim-study{' ' + flags if flags else ''}`)",
        "",
        f"- date: {dt.date.today()}; machine: {machine(args.device)}",
        f"- setting `{setting_id(args)}`, from the result cells in `results/{setting_id(args)}/` (each names "
        f"its command and commit); last written by `emma-sim-study {' '.join(sys.argv[1:])}`",
        f"- task `{args.task}`; layouts: {sets}; {args.demos_per_layout} demos per training layout "
        "(no-op frames dropped, the rest replayed without the waits; DART noise std "
        f"{args.action_noise} m on the repeats; the repeats start up to {args.start_offset} m and "
        f"{args.start_yaw} rad off the home pose), PNG frames; segments from "
        f"{SEGMENT_SOURCES[args.segments]}; actions scaled by {args.action_normalization}",
        f"- training: `lerobot-train`, backbone `{args.backbone}`{layers} ({args.dtype}, lora_rank "
        f"{args.lora_rank}), {args.steps} steps of batch {args.batch_size}, lr {args.lr} cosine to 1e-5 "
        "after "
        f"{args.warmup_steps} warm-up steps, action-input noise {args.action_input_noise_bins} bins, "
        f"{f'token losses focal-weighted (gamma {args.focal_gamma}), ' if args.focal_gamma else ''}training "
        f"seeds: {seeds_label}; eval: `lerobot-eval --env.type=simpler_bridge`, batch "
        f"{args.eval_batch_size}, one episode per layout (env seed = layout)",
        "",
        *pooled_table(summary),
        "",
        "Each cell (variant, training seed):",
        "",
        "| variant | seed | layouts | success | action-token accuracy, teacher-forced | greedy actions "
        "exact | generations parsed | training | eval s/episode |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        wins, n = sum(row["successes"].values()), len(row["successes"])
        accuracy = f"{row['action_accuracy']:.1%}" if "action_accuracy" in row else "-"
        greedy = f"{row['greedy_exact']:.1%}" if "greedy_exact" in row else "-"
        parse = f"{row['parse_rate']:.0%}" if row.get("parse_rate") is not None else "-"
        train = f"{row['train_s'] / 60:.1f} min" if "train_s" in row else "-"
        eval_s = f"{row['s_per_episode']:.1f}" if "s_per_episode" in row else "-"
        seed = "-" if row.get("seed") is None else row["seed"]
        lines.append(
            f"| {row['variant']} | {seed} | {row['layouts']} | {wins}/{n} ({wins / n:.0%}) | {accuracy} | "
            f"{greedy} | {parse} | {train} | {eval_s} |"
        )
    failed = {
        label(row): [int(k) for k, ok in row["successes"].items() if not ok]
        for row in rows
        if row["layouts"] == "train"
    }
    misses = {
        label(row): [row["first_miss"][k] for k in sorted(row["first_miss"], key=int)]
        for row in rows
        if row["layouts"] == "train" and "first_miss" in row
    }
    margins = {
        label(row): sorted(row["first_frame_p"].values())
        for row in rows
        if row["layouts"] == "train" and "first_frame_p" in row
    }
    reused = {row["variant"]: row["weights"] for row in rows if "weights" in row}
    if reused:
        lines += [
            "",
            "Evaluated on another variant's weights (inference settings only, so no training or open-loop "
            "columns): "
            + "; ".join(f"{v}: {w}'s checkpoint with {' '.join(INFERENCE[v][1])}" for v, w in reused.items()),
        ]
    lines += [
        "",
        "Failed training layouts: " + "; ".join(f"{v}: {ids or 'none'}" for v, ids in failed.items()),
        "",
        "Greedy actions (training frames, prompt only, as in closed loop): the first frame of each training "
        "episode whose action is not the demonstration's (None: every frame exact): "
        + "; ".join(f"{v}: {frames}" for v, frames in misses.items()),
    ]
    if margins:
        lines += [
            "",
            "First frames, teacher-forced: the probability of each training episode's least likely target "
            "token (the arm starts at the same pose in every layout, so the objects alone decide it; below "
            "0.5 another token may win): "
            + "; ".join(
                f"{v}: min {p[0]:.2f}, median {p[len(p) // 2]:.2f}, {sum(x < 0.5 for x in p)} of {len(p)} "
                "below 0.5"
                for v, p in margins.items()
            ),
        ]
    return "\n".join(lines)


def label(row: dict) -> str:
    """`emma_x, seed 1000`; a reference row: its name."""
    return row["variant"] + ("" if row.get("seed") is None else f", seed {row['seed']}")


def pooled_table(summary: list[dict]) -> list[str]:
    """Per variant and layout set: success per seed, their mean and range, the pooled rate and its 95 %
    Wilson interval."""
    lines = [
        "| variant | layouts | seeds | success per seed | mean | range (layouts) | pooled | 95 % interval "
        "(Wilson) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in summary:
        runs = row["runs"]
        seeds = ", ".join("-" if run["seed"] is None else str(run["seed"]) for run in runs)
        per_seed = ", ".join(f"{run['wins']}/{run['n']}" for run in runs)
        (wins, trials), (low, high) = row["pooled"], row["interval"]
        lines.append(
            f"| {row['variant']} | {row['layouts']} | {seeds} | {per_seed} | {row['mean']:.0%} | "
            f"{row['range'][0]}-{row['range'][1]} | {wins}/{trials} ({wins / trials:.0%}) | "
            f"{low:.0%}-{high:.0%} |"
        )
    return lines


def chart(summary: list[dict], path: Path) -> None:
    """Bar chart of the pooled success rates with their 95 % Wilson intervals, one bar per variant and
    layout set, each seed's rate as a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{textwrap.fill(r['variant'], 16)}\n({r['layouts']})" for r in summary]
    rates = [100 * r["pooled"][0] / r["pooled"][1] for r in summary]
    errors = [
        [rate - 100 * r["interval"][0] for rate, r in zip(rates, summary, strict=True)],
        [100 * r["interval"][1] - rate for rate, r in zip(rates, summary, strict=True)],
    ]
    colours = ["#999999" if "expert" in r["variant"] else "#3b75af" for r in summary]
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(summary)), 4))
    bars = ax.bar(range(len(summary)), rates, color=colours, yerr=errors, capsize=3, ecolor="#333333")
    for index, row in enumerate(summary):
        dots = [100 * run["wins"] / run["n"] for run in row["runs"]]
        ax.plot([index] * len(dots), dots, "o", color="#d62728", markersize=3)
    for bar, rate in zip(bars, rates, strict=True):
        ax.text(bar.get_x() + bar.get_width() / 2, 2, f"{rate:.0f}%", ha="center", fontsize=8, color="white")
    ax.set_xticks(range(len(summary)), labels, fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("closed-loop success (%)")
    ax.set_title("lerobot-eval, simpler_bridge: pooled over seeds, 95 % Wilson", fontsize=10)
    ax.set_xlabel(
        "bars: pooled rate; whiskers: 95 % Wilson interval; dots: seeds; grey: scripted experts", fontsize=7
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
