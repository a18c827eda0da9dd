"""The study's variants: what `lerobot-train` trains (their policy flags) and the inference-only rows that
evaluate a trained variant's checkpoint with other `lerobot-eval` flags."""

from __future__ import annotations

import argparse

# variant -> its lerobot-train policy flags
VARIANTS = {
    "openvla": ["--policy.cot_format=openvla"],
    "emma_x": ["--policy.cot_format=emma_x"],
}
# inference-time variants: the trained variant whose checkpoint they evaluate, and their lerobot-eval flags
INFERENCE_VARIANTS = {
    "emma_x background": (
        "emma_x",
        [
            "--policy.reasoning_refresh=background",
            "--policy.background_tokens_per_step=8",
            "--policy.background_first_step=generate",
        ],
    ),
    "emma_x every 5 steps (high level)": ("emma_x", ["--policy.reasoning_refresh=every_n_steps"]),
    "emma_x every 5 steps (all reasoning)": (
        "emma_x",
        ["--policy.reasoning_refresh=every_n_steps", "--policy.reuse_scope=all_reasoning"],
    ),
}
# Emma-X trained on reasoning written for earlier frames (`policy/stale_reasoning.py`): half the samples act
# on the reasoning of a frame 1-30 steps back (an episode is 20-28 steps; `background` acts before its first
# answer, ~24 steps in, on none), with and without its age written as input; and the refresh modes that
# reuse reasoning, at their default settings, on their checkpoints and on the plain one
# (`--stale-reasoning`; the plain one's every-5-steps row is the refresh variant of that name)
_STALE_FLAGS = [
    "--policy.cot_format=emma_x",
    "--policy.stale_reasoning_prob=0.5",
    "--policy.stale_reasoning_max_steps=30",
]
STALE = {
    "emma_x stale reasoning": _STALE_FLAGS,
    "emma_x aged stale reasoning": [*_STALE_FLAGS, "--policy.stale_reasoning_age_input=true"],
}
STALE_INFERENCE = {
    f"{weights}{suffix}": (weights, flags)
    for weights in ("emma_x", *STALE)
    for suffix, flags in (
        (" every 5 steps (high level)", ["--policy.reasoning_refresh=every_n_steps"]),
        (" background (defaults)", ["--policy.reasoning_refresh=background"]),
    )
}
# ECoT (Zawalski et al. 2024), the paper's main comparison; its MOVE REASONING is the heuristic annotator's
ECOT = {"ecot": ["--policy.cot_format=ecot"]}
ABLATIONS = {
    "emma_x w/o motion plan": ["--policy.cot_format=emma_x", "--policy.without_motion_plan=true"],
    "emma_x w/o look-ahead gripper": [
        "--policy.cot_format=emma_x",
        "--policy.without_lookahead_gripper=true",
    ],
    "emma_x w/o grounded reasoning": [
        "--policy.cot_format=emma_x",
        "--policy.without_grounded_reasoning=true",
    ],
}

# every variant by name: the trained ones with their lerobot-train flags, the inference-only ones
TRAINED = {**VARIANTS, **ECOT, **ABLATIONS, **STALE}
INFERENCE = {**INFERENCE_VARIANTS, **STALE_INFERENCE}


def study_order(cell: dict) -> tuple:
    """References first, then the variants as the study runs them (trained, then inference-only), each
    by seed."""
    order = [*TRAINED, *INFERENCE]
    known = order.index(cell["variant"]) if cell["variant"] in order else len(order)
    return (cell["seed"] is not None, known, cell["seed"] or 0)


def select(args: argparse.Namespace) -> tuple[dict[str, list[str]], dict[str, tuple[str, list[str]]]]:
    """The trained and the inference-only variants that `--ecot`, `--ablations`, `--stale-reasoning`,
    `--refresh-variants` and `--variants` ask for; an unknown name in `--variants` stops with the choices."""
    stale = args.stale_reasoning or args.variants
    variants = {
        **VARIANTS,
        **(ECOT if args.ecot else {}),
        **(ABLATIONS if args.ablations else {}),
        **(STALE if stale else {}),
    }
    inference = {
        **(INFERENCE_VARIANTS if args.refresh_variants or args.variants else {}),
        **(STALE_INFERENCE if stale else {}),
    }
    if args.variants:
        wanted = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in wanted if v not in variants and v not in inference]
        if unknown:
            raise SystemExit(f"unknown variants {unknown}; choose from {[*variants, *inference]}")
        inference = {v: inference[v] for v in wanted if v in inference}
        variants = {v: variants[v] for v in wanted if v in variants}
    return variants, inference
