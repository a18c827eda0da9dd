"""Benchmark: per-step latency of `EmmaPolicy.select_action`, OpenVLA baseline vs Emma-X reasoning modes.

    python scripts/bench_policy.py [--steps 40] [--size tiny|7b] [--device cpu|cuda] [--no-record]

Same random backbone (tiny on the CPU in float32; `--size 7b` is openvla-7b's architecture in bfloat16,
for a GPU), same process, batch 1, `--steps` control steps per mode on synthetic observations (random
224 image and state, a fixed task). Random weights write arbitrary text that never stops, so every Emma-X
generation runs to its fixed budget: `max_new_tokens` is set to the length of a realistic Emma-X target
(~140 ids, reasoning + NEXT GRIPPER + MOVEMENT + one POLICIES group + EOS). The real model does all the
compute (prefill + that many decode steps, and the background mode's shared passes); only the *values* of
the ids it returns are replaced by that target, so the parser finds the tags, the reuse modes have a
prefix to reuse and a background answer ends (and is taken into use) after exactly that many ids. The
tokens/step are therefore those of this forced budget, not of a trained model. `until_segment_end` sees a
synthetic gripper pixel that reaches the target's NEXT GRIPPER every 4th step. Writes the `bench_policy`
section of docs/benchmarks.md (one per size).
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import math
import sys
import time
from typing import Any

import numpy as np
import torch
from benchlib import machine, publish
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_emma import schema
from lerobot_emma.labels.motion import describe_motions
from lerobot_emma.model.configuration import openvla_7b_config
from lerobot_emma.model.generation import GenerationOutput
from lerobot_emma.model.modeling import OpenVLAModel
from lerobot_emma.policy import refresh
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import EMMA_GRID, make_emma_pre_post_processors
from lerobot_emma.reasoning.cot import CotFields
from lerobot_emma.reasoning.targets import build_target

CAMERA = "observation.images.image_0"
TASK = "put the carrot on the plate"
LOOKAHEAD = (120, 96)
START = (190, 170)  # the synthetic gripper walks from here to LOOKAHEAD in 3 steps, then starts over
CHUNK = 4  # POLICIES groups of the chunked modes' target (a `--policy.chunk_size=4` model)
EVERY_N = {"reasoning_refresh": "every_n_steps", "reasoning_refresh_steps": 5}
UNTIL_END = {"reasoning_refresh": "until_segment_end", "reasoning_refresh_steps": 5}
ACTIONS_ONLY = {"reuse_scope": "all_reasoning"}
CHUNKED = {"reuse_scope": "all_reasoning", "chunk_size": CHUNK, "execute_action_chunk": True}
BACKGROUND = {"reasoning_refresh": "background"}  # 6 tokens per step, the first steps act (the defaults)
FIRST_GENERATES = {"background_first_step": "generate"}
BASELINE = "openvla (baseline)"
MODES = [
    (BASELINE, {"cot_format": "openvla"}),
    ("emma_x every_step", {}),
    ("emma_x every_n_steps N=5", EVERY_N),
    ("emma_x until_segment_end", UNTIL_END),
    ("emma_x every_n_steps N=5, all_reasoning", {**EVERY_N, **ACTIONS_ONLY}),
    ("emma_x until_segment_end, all_reasoning", {**UNTIL_END, **ACTIONS_ONLY}),
    (f"emma_x every_n_steps N=5, all_reasoning, chunk {CHUNK}", {**EVERY_N, **CHUNKED}),
    (f"emma_x until_segment_end, all_reasoning, chunk {CHUNK}", {**UNTIL_END, **CHUNKED}),
    ("emma_x background k=6", BACKGROUND),
    ("emma_x background k=8", {**BACKGROUND, "background_tokens_per_step": 8}),
    ("emma_x background k=6, first step generates", {**BACKGROUND, **FIRST_GENERATES}),
]


def config(device: str, dtype: str, **overrides: Any) -> EmmaConfig:
    cfg = EmmaConfig(backbone="tiny", device=device, dtype=dtype, push_to_hub=False, **overrides)
    cfg.input_features = {
        CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return cfg


def build_policy(
    size: str, device: str, overrides: dict[str, Any], backbone: OpenVLAModel | None
) -> EmmaPolicy:
    """The tiny policy; for `7b` the same policy on `backbone` (openvla-7b's architecture, random bf16,
    shared by every mode: the tokenizer and image pipeline are the tiny's, the same as the 7B's)."""
    dtype = "float32" if size == "tiny" else "bfloat16"
    policy = EmmaPolicy(config(device, dtype, **overrides))
    if backbone is not None:
        policy._set_backbone(backbone)
    return policy.to(device).eval()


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
    """Replaces the modes' generation functions: real compute, scripted id values, tokens per mode."""

    def __init__(self, targets: dict[str, list[int]]) -> None:
        self.targets, self.mode, self.counting, self.tokens = targets, "", False, {}
        self.refreshed = False  # whether a full generation (the prompt alone) ran since it was reset
        self.real = (refresh.greedy_generate, refresh.generate_action_ids, refresh.advance)
        refresh.greedy_generate, refresh.generate_action_ids, refresh.advance = (
            self.greedy_generate,
            self.actions,
            self.advance,
        )

    def greedy_generate(self, model, pixel_values, prompts, max_new_tokens, **kwargs) -> GenerationOutput:
        self.real[0](model, pixel_values, prompts, max_new_tokens, stop_at_eos=False)
        self._count(max_new_tokens * len(prompts))
        out = [torch.tensor(self._rest(torch.as_tensor(p).tolist()), dtype=torch.long) for p in prompts]
        return GenerationOutput(out, torch.ones(len(prompts), dtype=torch.bool))

    def actions(self, model, pixel_values, prompts, *args, **kwargs) -> torch.Tensor:
        ids = self.real[1](model, pixel_values, prompts, *args, **kwargs)
        self._count(ids.numel())
        return ids

    def advance(self, model, streams, tokens) -> int:
        """The shared passes as they run; then a background answer's ids are the target's, as far as it
        got (it ends where the target ends)."""
        before = sum(len(s.ids) for s in streams)
        passes = self.real[2](model, streams, tokens)
        self._count(sum(len(s.ids) for s in streams) - before)
        target = self.targets[self.mode]
        for stream in streams:
            if stream.eos_token_id is not None:  # a background answer (the action rows have no EOS)
                stream.ids = target[: len(stream.ids)]
                stream.ended = len(stream.ids) >= len(target)
        return passes

    def _count(self, tokens: int) -> None:
        if self.counting:
            self.tokens[self.mode] = self.tokens.get(self.mode, 0) + tokens

    def _rest(self, ids: list[int]) -> list[int]:
        """The mode's target after the reused prefix that `ids` (prompt + prefix) ends with."""
        target = self.targets[self.mode]
        reused = next((k for k in range(len(target), 0, -1) if ids[-k:] == target[:k]), 0)
        self.refreshed |= reused == 0
        return target[reused:]


def observation(step: int, device: str) -> dict[str, Any]:
    t = (step % 4) / 3
    pixel = [(s + t * (e - s)) / EMMA_GRID for s, e in zip(START, LOOKAHEAD, strict=True)]
    return {
        CAMERA: torch.rand(1, 3, 224, 224, device=device),
        "observation.state": torch.randn(1, 7, device=device),
        "task": [TASK],
        schema.GRIPPER_PX: torch.tensor([pixel], device=device),
    }


def measure(steps: int, size: str, device: str) -> dict[str, dict[str, Any]]:
    """Per mode: every step's latency, staleness and whether it ran a full generation, and tokens/step.
    Modes take turns at every step, so load from other processes on the machine hits them alike."""
    torch.manual_seed(0)
    backbone = None
    if size == "7b":
        backbone = OpenVLAModel.from_config(openvla_7b_config(), device=device, dtype=torch.bfloat16).eval()
    policies = {name: build_policy(size, device, overrides, backbone) for name, overrides in MODES}
    counter = Counted({name: scripted_target(policy) for name, policy in policies.items()})
    pres = {name: make_emma_pre_post_processors(p.config)[0] for name, p in policies.items()}
    runs: dict[str, dict[str, list]] = {name: {"s": [], "full": [], "stale": []} for name in policies}
    with torch.inference_mode():
        for step in range(-1, steps):  # step -1: warm-up, then a fresh episode
            observations = observation(step, device)
            for name, policy in policies.items():
                policy.config.max_new_tokens = len(counter.targets[name]) + 1  # + the EOS step
                batch = pres[name](dict(observations))
                counter.mode, counter.counting, counter.refreshed = name, step >= 0, False
                _sync(device)
                start = time.perf_counter()
                policy.select_action(batch)
                _sync(device)
                run = runs[name]
                run["s"].append(time.perf_counter() - start)
                run["full"].append(counter.refreshed)
                run["stale"].append(policy.last_staleness[0])
                if step < 0:
                    policy.reset()
                    for values in run.values():
                        values.clear()
    for name, run in runs.items():
        run["tokens"] = counter.tokens.get(name, 0) / steps
        run["budget"] = len(counter.targets[name]) + 1
    return runs


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def stats(run: dict[str, Any]) -> dict[str, float]:
    """Latency (ms: mean, p95, max, first step, mean between full generations), staleness, and the longest
    run of steps without a new reasoning coming into use."""
    ms = 1000 * np.asarray(run["s"])
    between = [t for t, full in zip(ms, run["full"], strict=True) if not full]
    stale = [s for s in run["stale"] if s is not None]
    return {
        "mean": float(ms.mean()),
        "p95": float(np.percentile(ms, 95)),
        "max": float(ms.max()),
        "max_after_first": float(ms[1:].max()) if len(ms) > 1 else float("nan"),
        "between": float(np.mean(between)) if between else float("nan"),
        "stale_mean": float(np.mean(stale)) if stale else float("nan"),
        "stale_max": float(max(stale)) if stale else float("nan"),
        "gap": float(_longest_gap(run["stale"])),
    }


def _longest_gap(staleness: list[int | None]) -> float:
    """The most steps in a row without a new reasoning coming into use (steps without any reasoning
    count as such); one comes into use where the staleness does not grow by one. NaN: never any."""
    if all(s is None for s in staleness):
        return math.nan
    longest = run = 1
    for before, now in itertools.pairwise(staleness):
        new = now is not None and (before is None or now != before + 1)
        run = 1 if new else run + 1
        longest = max(longest, run)
    return longest


def _number(value: float, form: str) -> str:
    return form.format(value) if math.isfinite(value) else "-"


def _verdict(ok: bool) -> str:
    return "met" if ok else "not met"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--size", choices=("tiny", "7b"), default="tiny")
    parser.add_argument("--device", default=None, help="default: cpu for tiny, cuda for 7b")
    parser.add_argument("--no-record", action="store_true", help="do not rewrite docs/benchmarks.md")
    args = parser.parse_args()
    device = args.device or ("cuda" if args.size == "7b" else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit(
            f"--device {device}: no CUDA device here (--size 7b is about 16 GB in bf16, meant for a GPU)"
        )

    runs = measure(args.steps, args.size, device)
    rows = {name: stats(run) for name, run in runs.items()}
    base = rows[BASELINE]
    lines = [
        f"## Policy step latency, `{args.size}` (`scripts/bench_policy.py`)",
        "",
        f"- date: {dt.date.today().isoformat()}; device: {device}; machine: {machine(device)}",
        f"- command: `{' '.join(['python', 'scripts/bench_policy.py', *sys.argv[1:]])}`",
        f"- workload: {args.size} random backbone, batch 1, {args.steps} `select_action` calls per mode "
        "after a warm-up, modes interleaved step by step (preprocessing not timed). Random weights never "
        "stop, so a full Emma-X generation is forced to the length of a realistic target (budget column: "
        f"reasoning + NEXT GRIPPER + MOVEMENT + 1 POLICIES group, or {CHUNK} for the chunked modes, + EOS) "
        "and the id values are replaced by that target, so the reuse modes find their prefix and a "
        "background answer ends after the budget; tokens/step come from these budgets, not from a trained "
        "model. "
        "`until_segment_end` sees a gripper pixel that reaches the look-ahead every 4th step; N=5 is ECoT's "
        "`max_freezing_time`. Each latency column is relative to the same statistic of the baseline. "
        "*Between refreshes* = the steps that ran no full generation. *Staleness* = steps since the frame "
        "the reasoning in use was generated on; *longest reuse* = most steps in a row without a new "
        "reasoning coming into use",
        "",
        "| mode | budget | full generations | mean ms | mean | p95 | max | max after step 1 "
        "| between refreshes | staleness mean / max | longest reuse (steps) | generated tokens/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *[_row(name, r, base, runs[name], args.steps) for name, r in rows.items()],
        "",
        *_goals(rows, base),
    ]
    publish(
        "\n".join(lines),
        f"bench_policy_{args.size}" if args.size != "tiny" else "bench_policy",
        not args.no_record,
    )


def _row(name: str, r: dict[str, float], base: dict[str, float], run: dict[str, Any], steps: int) -> str:
    budget = "-" if name == BASELINE else run["budget"]
    return (
        f"| {name} | {budget} | {sum(run['full'])}/{steps} | {r['mean']:,.1f} "
        f"| {r['mean'] / base['mean']:.2f}x "
        f"| {r['p95'] / base['p95']:.2f}x | {r['max'] / base['max']:.2f}x "
        f"| {r['max_after_first'] / base['max_after_first']:.2f}x "
        f"| {_number(r['between'] / base['mean'], '{:.2f}x')} "
        f"| {_number(r['stale_mean'], '{:.1f}')} / {_number(r['stale_max'], '{:.0f}')} "
        f"| {_number(r['gap'], '{:.0f}')} | {run['tokens']:,.1f} |"
    )


def _goals(rows: dict[str, dict[str, float]], base: dict[str, float]) -> list[str]:
    """The background mode's goal (max <= 2x, mean <= 1.5x, a new reasoning at least every 25 steps)."""
    lines = [
        "Goal of the background mode: max step latency <= 2.0x and mean <= 1.5x the baseline, with a new "
        "reasoning in use at least every 25 steps."
    ]
    for name, r in rows.items():
        if "background" not in name:
            continue
        mean, peak, after = (
            r["mean"] / base["mean"],
            r["max"] / base["max"],
            r["max_after_first"] / base["max_after_first"],
        )
        fresh = math.isfinite(r["gap"]) and r["gap"] <= 25
        lines.append(
            f"- {name}: mean {mean:.2f}x ({_verdict(mean <= 1.5)}), "
            f"max {peak:.2f}x ({_verdict(peak <= 2.0)}), "
            f"max after the first step {after:.2f}x ({_verdict(after <= 2.0)}), longest reuse "
            f"{_number(r['gap'], '{:.0f}')} steps ({_verdict(fresh)})"
        )
    return lines


if __name__ == "__main__":
    main()
