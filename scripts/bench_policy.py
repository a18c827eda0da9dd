"""Benchmark: per-step latency of `EmmaPolicy.select_action`, OpenVLA baseline vs Emma-X reasoning modes.

    python scripts/bench_policy.py [--steps 20] [--no-record]

Same tiny random backbone (CPU, float32), same process, batch 1, `--steps` control steps per mode on
synthetic observations (random 224 image and state, a fixed task). Random weights write arbitrary text that
never stops, so every Emma-X generation runs to its fixed budget: `max_new_tokens` is set to the length of a
realistic Emma-X target (~120 ids, reasoning + NEXT GRIPPER + MOVEMENT + one POLICIES group + EOS). The
real model does all the compute (prefill + that many decode steps); only the *values* of the ids it returns
are replaced by that target, so the parser finds the tags and the reuse modes have a prefix to reuse. The
tokens/step are therefore those of this forced budget, not of a trained model. `until_segment_end` sees a
synthetic gripper pixel that reaches the target's NEXT GRIPPER every 4th step. Writes the `bench_policy`
section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import sys
import time
from typing import Any

import numpy as np
import torch
from benchlib import machine, publish
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_emma import modeling_emma, schema
from lerobot_emma.configuration_emma import EmmaConfig
from lerobot_emma.labels.motion import describe_motions
from lerobot_emma.model.generation import GenerationOutput
from lerobot_emma.modeling_emma import EmmaPolicy
from lerobot_emma.processor_emma import EMMA_GRID, make_emma_pre_post_processors
from lerobot_emma.reasoning.cot import CotFields, build_target

CAMERA = "observation.images.image_0"
TASK = "put the carrot on the plate"
LOOKAHEAD = (120, 96)
START = (190, 170)  # the synthetic gripper walks from here to LOOKAHEAD in 3 steps, then starts over
CHUNK = 4  # POLICIES groups of the chunked modes' target (a `--policy.chunk_size=4` model)
EVERY_N = {"reasoning_refresh": "every_n_steps", "reasoning_refresh_steps": 5}
UNTIL_END = {"reasoning_refresh": "until_segment_end", "reasoning_refresh_steps": 5}
ACTIONS_ONLY = {"reuse_scope": "all_reasoning"}
CHUNKED = {"reuse_scope": "all_reasoning", "chunk_size": CHUNK, "execute_action_chunk": True}
MODES = [
    ("openvla (baseline)", {"cot_format": "openvla"}),
    ("emma_x every_step", {}),
    ("emma_x every_n_steps N=5", EVERY_N),
    ("emma_x until_segment_end", UNTIL_END),
    ("emma_x every_n_steps N=5, all_reasoning", {**EVERY_N, **ACTIONS_ONLY}),
    ("emma_x until_segment_end, all_reasoning", {**UNTIL_END, **ACTIONS_ONLY}),
    (f"emma_x every_n_steps N=5, all_reasoning, chunk {CHUNK}", {**EVERY_N, **CHUNKED}),
    (f"emma_x until_segment_end, all_reasoning, chunk {CHUNK}", {**UNTIL_END, **CHUNKED}),
]


def config(**overrides: Any) -> EmmaConfig:
    cfg = EmmaConfig(backbone="tiny", device="cpu", dtype="float32", push_to_hub=False, **overrides)
    cfg.input_features = {
        CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return cfg


def scripted_target(policy: EmmaPolicy) -> list[int]:
    """A realistic Emma-X answer (without EOS): one segment's grounded reasoning and `chunk_size` action
    groups."""
    fields = CotFields(
        reason="The carrot is on the counter to the left of the plate and the gripper is above it, so the "
        "robot must lower the gripper and close it around the carrot",
        subtask="Grasp the carrot",
        gripper_next=LOOKAHEAD,
        movement=describe_motions(np.array([[0.02, -0.01, -0.03, 0.0, 0.0, 0.01, 0.0]]))[0],
        actions=[[128, 120 + g, 100, 128, 128, 130, 0] for g in range(policy.config.chunk_size)],
    )
    return build_target(policy.tokenizer, fields, "emma_x", action_tokenizer=policy.action_tokenizer).ids[:-1]


class Counted:
    """Replaces the policy's generation functions: real compute, scripted id values, tokens per mode."""

    def __init__(self, targets: dict[str, list[int]]) -> None:
        self.targets, self.mode, self.counting, self.tokens = targets, "", False, {}
        self.refreshed = False  # whether a full generation (the prompt alone) ran since it was reset
        self.real_generate, self.real_actions = (
            modeling_emma.greedy_generate,
            modeling_emma.generate_action_ids,
        )
        modeling_emma.greedy_generate, modeling_emma.generate_action_ids = self.greedy_generate, self.actions

    def greedy_generate(self, model, pixel_values, prompts, max_new_tokens, **kwargs) -> GenerationOutput:
        self.real_generate(model, pixel_values, prompts, max_new_tokens, stop_at_eos=False)
        self._count(max_new_tokens * len(prompts))
        out = [torch.tensor(self._rest(torch.as_tensor(p).tolist()), dtype=torch.long) for p in prompts]
        return GenerationOutput(out, torch.ones(len(prompts), dtype=torch.bool))

    def actions(self, model, pixel_values, prompts, *args, **kwargs) -> torch.Tensor:
        ids = self.real_actions(model, pixel_values, prompts, *args, **kwargs)
        self._count(ids.numel())
        return ids

    def _count(self, tokens: int) -> None:
        if self.counting:
            self.tokens[self.mode] = self.tokens.get(self.mode, 0) + tokens

    def _rest(self, ids: list[int]) -> list[int]:
        """The mode's target after the reused prefix that `ids` (prompt + prefix) ends with."""
        target = self.targets[self.mode]
        reused = next((k for k in range(len(target), 0, -1) if ids[-k:] == target[:k]), 0)
        self.refreshed |= reused == 0
        return target[reused:]


def observation(step: int) -> dict[str, Any]:
    t = (step % 4) / 3
    pixel = [(s + t * (e - s)) / EMMA_GRID for s, e in zip(START, LOOKAHEAD, strict=True)]
    return {
        CAMERA: torch.rand(1, 3, 224, 224),
        "observation.state": torch.randn(1, 7),
        "task": [TASK],
        schema.GRIPPER_PX: torch.tensor([pixel]),
    }


def measure(steps: int) -> dict[str, dict[str, float]]:
    """Per mode: mean/median ms and tokens per step. Modes take turns at every step, so load from other
    processes on the machine hits them alike."""
    torch.manual_seed(0)
    policies = {name: EmmaPolicy(config(**overrides)).eval() for name, overrides in MODES}
    counter = Counted({name: scripted_target(policy) for name, policy in policies.items()})
    pres = {name: make_emma_pre_post_processors(p.config)[0] for name, p in policies.items()}
    times: dict[str, list[float]] = {name: [] for name in policies}
    refreshed: dict[str, list[bool]] = {name: [] for name in policies}
    with torch.inference_mode():
        for step in range(-1, steps):  # step -1: warm-up, then a fresh episode
            observations = observation(step)
            for name, policy in policies.items():
                policy.config.max_new_tokens = len(counter.targets[name]) + 1  # + the EOS step
                batch = pres[name](dict(observations))
                counter.mode, counter.counting, counter.refreshed = name, step >= 0, False
                start = time.perf_counter()
                policy.select_action(batch)
                times[name].append(time.perf_counter() - start)
                refreshed[name].append(counter.refreshed)
                if step < 0:
                    policy.reset()
                    times[name].clear()
                    refreshed[name].clear()
    rows = {
        name: {
            "ms": 1000 * float(np.mean(t)),
            "between": 1000 * _mean_between(t, refreshed[name]),
            "refreshes": sum(refreshed[name]),
            "tokens": counter.tokens.get(name, 0) / steps,
            "budget": len(counter.targets[name]) + 1,
        }
        for name, t in times.items()
    }
    return rows


def _mean_between(times: list[float], refreshed: list[bool]) -> float:
    """Mean time of the steps that ran no full generation (NaN when every step did)."""
    between = [t for t, full in zip(times, refreshed, strict=True) if not full]
    return float(np.mean(between)) if between else float("nan")


def _number(value: float, form: str) -> str:
    return form.format(value) if math.isfinite(value) else "-"


def _verdict(ratio: float) -> str:
    return "met" if ratio <= 1.5 else "not met"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--no-record", action="store_true", help="do not rewrite docs/benchmarks.md")
    args = parser.parse_args()

    rows = measure(args.steps)
    base = rows[MODES[0][0]]
    reuse = {name: r for name, r in rows.items() if "every_n" in name or "until" in name}
    best_mean = min(reuse, key=lambda name: reuse[name]["ms"])
    best_between = min(reuse, key=lambda name: reuse[name]["between"])
    lines = [
        "## Policy step latency (`scripts/bench_policy.py`)",
        "",
        f"- date: {dt.date.today().isoformat()}; device: cpu; machine: {machine('cpu')}",
        f"- command: `{' '.join(['python', 'scripts/bench_policy.py', *sys.argv[1:]])}`",
        f"- workload: tiny random backbone (float32), batch 1, {args.steps} `select_action` calls per mode "
        "after a warm-up, modes interleaved step by step (preprocessing not timed). Random weights never "
        "stop, so a full Emma-X generation is forced to the length of a realistic target (budget column: "
        f"reasoning + NEXT GRIPPER + MOVEMENT + 1 POLICIES group, or {CHUNK} for the chunked modes, + EOS) "
        "and the id values are replaced by that target, so the reuse modes find their prefix; tokens/step "
        "come from these budgets, not from a trained model. `until_segment_end` sees a gripper pixel that "
        "reaches the look-ahead every 4th step; N=5 is ECoT's `max_freezing_time`. *Between refreshes* = "
        "the steps that ran no full generation (a reuse, or a queued chunk action)",
        "",
        "| mode | budget | full generations | mean ms/step | mean vs baseline | between refreshes ms/step "
        "| between vs baseline | generated tokens/step |",
        "|---|---|---|---|---|---|---|---|",
        *[
            f"| {name} | {'-' if name == MODES[0][0] else r['budget']} | {r['refreshes']}/{args.steps} "
            f"| {r['ms']:,.1f} | {r['ms'] / base['ms']:.2f}x | {_number(r['between'], '{:,.1f}')} "
            f"| {_number(r['between'] / base['ms'], '{:.2f}x')} | {r['tokens']:,.1f} |"
            for name, r in rows.items()
        ],
        "",
        "Goal: a reuse mode within 1.5x of the baseline latency.",
        f"- between refreshes: {_verdict(reuse[best_between]['between'] / base['ms'])} "
        f"(best: {best_between}, {reuse[best_between]['between'] / base['ms']:.2f}x)",
        f"- averaged over all steps, full generations included: "
        f"{_verdict(reuse[best_mean]['ms'] / base['ms'])} "
        f"(best: {best_mean}, {reuse[best_mean]['ms'] / base['ms']:.2f}x)",
    ]
    publish("\n".join(lines), "bench_policy", record=not args.no_record)


if __name__ == "__main__":
    main()
