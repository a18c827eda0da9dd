"""The closed-loop study in the Bridge sim: expert demos -> `lerobot-train` per CoT format -> `lerobot-eval`.

    python scripts/sim_study.py                                   # = make sim-study (CPU, tiny backbone)
    python scripts/sim_study.py --ecot                            # + the ECoT baseline
    python scripts/sim_study.py --ablations                       # + the paper's three ablations
    python scripts/sim_study.py --refresh-variants                # + Emma-X with cheaper reasoning refreshes
    python scripts/sim_study.py --train-layouts 0-17 --eval-layouts 18-23
    python scripts/sim_study.py --backbone openvla/openvla-7b --lora-rank 32 --device cuda \\
        --dtype bfloat16 --batch-size 16 --lr 5e-4 --steps 10000     # a GPU run (not run on CPU machines)

Stages, each a real command run as a user would, each skipped when its output exists (rerunning resumes):
1. `emma-record-expert`: `--demos-per-layout` scripted-expert demos of each training layout, the
   expert's waits dropped (`--drop_noops`) and, on the repeats, perturbed starts (`--start_offset`,
   `--start_yaw`) and DART noise on the executed moves (`--action_noise`), cut into segments at the
   expert's phases (`--segments phases`: HDBSCAN labels near-identical first frames "reach" on some layouts
   and "grasp" on others, docs/simulation.md item 19). Frames are written as PNG,
   not video: training then sees exactly the pixels the live env renders, where video compression would
   shift every pixel a little (and decoding costs time). With `--replay-actions grid` (the default) the
   same demos are recorded again with their frames replayed as a policy on the action-token grid sends
   the actions (bin centres), so a policy that predicts every action exactly reproduces its demos.
2. Two reference rows: the scripted expert, and the expert whose actions pass through the real
   processors' action scaling (`--action-normalization`) and the 256-bin action tokens (what a perfect
   policy could do).
3. `lerobot-train` per variant (same data, seed, steps and schedule): `emma_x`, `openvla` (actions only,
   the baseline), with `--ecot` the ECoT baseline (`--policy.cot_format=ecot`) and, with `--ablations`,
   `emma_x` without the motion plan / the look-ahead gripper / the grounded reasoning. With
   `--refresh-variants`, Emma-X's checkpoint is also evaluated with the cheaper reasoning refresh modes
   (`INFERENCE_VARIANTS`, no training of their own).
4. Open loop on the training frames: action-token accuracy (teacher forcing); on each episode's first
   frame, the teacher-forced probability of its least likely target token (the decision margin) and
   that token with the text before it (which decision it is); and
   greedy generation on every frame, in batches as `lerobot-eval` batches its envs: the share of frames
   acted exactly, the first frame of each episode that is not, and how often the generated text parses
   completely.
5. `lerobot-eval --env.type=simpler_bridge` per variant on the training layouts, and on `--eval-layouts`.
6. `study.json` under --out; with --record, the table in docs/benchmarks.md and docs/img/sim_study.png.

Needs the simulator (`make sim-setup`; the script sources nothing itself: run it through `make sim-study` or
after `source .sim/env.sh`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from benchlib import DOC, machine, publish

from lerobot_emma.envs.recorder import ExpertActor, rollout
from lerobot_emma.processor_emma import ACTION_MASK, INPUT_IDS, PROMPT_LENGTH
from lerobot_emma.progress import progress
from lerobot_emma.reasoning.cot import ACTION_DIM

REPO_ID = "local/sim_study"
SEGMENT_SOURCES = {"phases": "the expert's phases", "hdbscan": "HDBSCAN on the pose"}
IMG = DOC.parent / "img" / "sim_study.png"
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


def normalization_mapping(action_mode: str) -> dict[str, str]:
    """EmmaConfig's mapping with the action's mode replaced (`--action-normalization`)."""
    return {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": action_mode}


def layouts(spec: str) -> list[int]:
    """'0-17' / '0,3,5-7' -> sorted layout ids; '' -> []."""
    out: set[int] = set()
    for part in filter(None, (p.strip() for p in spec.split(","))):
        first, _, last = part.partition("-")
        out.update(range(int(first), int(last or first) + 1))
    return sorted(out)


def runs(values: list[int]) -> list[tuple[int, int]]:
    """Consecutive runs as (first, count): one `lerobot-eval` call each (its seeds are consecutive)."""
    result: list[tuple[int, int]] = []
    for value in values:
        if result and result[-1][0] + result[-1][1] == value:
            result[-1] = (result[-1][0], result[-1][1] + 1)
        else:
            result.append((value, 1))
    return result


def slug(variant: str) -> str:
    return variant.replace(" ", "_").replace("/", "").replace("-", "_")


@dataclass
class Study:
    args: argparse.Namespace

    @property
    def out(self) -> Path:
        return Path(self.args.out)

    @property
    def demos(self) -> Path:
        return self.out / "demos"

    def bin(self, name: str) -> str:
        return str(Path(sys.executable).parent / name)

    def run(self, command: list[str], log: Path) -> float:
        """Run a stage's command with its output in `log`; the wall time; fail with the log's tail."""
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
        started = time.perf_counter()
        with log.open("w") as handle:
            result = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env, check=False)
        if result.returncode:
            tail = log.read_text()[-3000:]
            raise SystemExit(f"sim_study: `{' '.join(command[:2])} ...` failed (log: {log}):\n{tail}")
        return time.perf_counter() - started

    # ------------------------------------------------------------------------------- 1. demos

    def record(self) -> None:
        """The demos. With `--replay-actions grid` (the default) in two passes: `emma-record-expert` as a
        user runs it (into `demos_expert`), then the same recording again, in this process, whose frames
        are those of the kept actions replayed as the policy would send them (`PolicyGrid` of the first
        pass: its labels, hence its action statistics, hence its grid). A policy that predicts every
        demonstrated action exactly then reproduces the demonstration exactly, closed loop."""
        if (self.demos / "meta" / "info.json").exists():
            print(f"[demos] {self.demos} exists: kept")
            return
        on_grid = self.args.replay_actions == "grid"
        first = self.out / "demos_expert" if on_grid else self.demos
        if not (first / "meta" / "info.json").exists():
            print(f"[demos] recording {len(self.seeds)} expert demos -> {first}")
            self.run(
                [self.bin("emma-record-expert"), *self.record_flags(first)], self.out / "logs" / "record.log"
            )
        if not on_grid:
            return
        from lerobot_emma.cli import parse_config, setup_console
        from lerobot_emma.envs.recorder import RecordConfig, record_expert

        setup_console()  # the builder's own progress bar, without the libraries' per-episode ones
        grid = PolicyGrid.from_dataset(first, self.args.n_action_bins, self.args.action_normalization)
        print(f"[demos] the same demos, their frames replayed as {grid} -> {self.demos}")
        cfg = parse_config(RecordConfig, self.record_flags(self.demos), prog="sim_study")
        summary = record_expert(cfg, replay_action=grid)
        same_grid(first, self.demos, summary.skipped)

    @property
    def seeds(self) -> list[int]:
        """Layout l's k-th demo has seed l + 24 k (lerobot-eval's seed l picks layout l % 24)."""
        train = layouts(self.args.train_layouts)
        return [layout + 24 * k for k in range(self.args.demos_per_layout) for layout in train]

    def record_flags(self, root: Path) -> list[str]:
        """`emma-record-expert`'s flags for the study's demos written to `root`."""
        return [
            f"--tasks=[{self.args.task}]",
            f"--seeds=[{','.join(map(str, self.seeds))}]",
            "--drop_noops=true",
            f"--action_noise={self.args.action_noise}",
            f"--start_offset={self.args.start_offset}",
            f"--start_yaw={self.args.start_yaw}",
            f"--dataset.segments={self.args.segments}",
            f"--dataset.root={root}",
            f"--dataset.repo_id={REPO_ID}",
            "--dataset.use_videos=false",
            "--dataset.resume=true",
            "--dataset.annotator.move_reasoning=true",  # ECoT's MOVE REASONING, for the ecot variant
        ]

    # ---------------------------------------------------------------------------- 3. training

    def checkpoint(self, variant: str) -> Path:
        return self.out / "train" / slug(variant) / "checkpoints" / "last" / "pretrained_model"

    def train(self, variant: str, flags: list[str]) -> float:
        """`lerobot-train` for one variant; its wall time (from the saved record when already trained)."""
        folder = self.out / "train" / slug(variant)
        record = folder / "emma_study_train.json"
        if self.checkpoint(variant).is_dir() and record.exists():
            print(f"[train] {variant}: checkpoint exists: kept")
            return json.loads(record.read_text())["train_s"]
        shutil.rmtree(folder, ignore_errors=True)  # an interrupted run: lerobot-train wants a fresh folder
        a = self.args
        print(f"[train] {variant}: lerobot-train, {a.steps} steps of batch {a.batch_size}")
        seconds = self.run(
            [
                self.bin("lerobot-train"),
                "--policy.type=emma",
                f"--policy.backbone={a.backbone}",
                f"--policy.tiny_layers={a.tiny_layers}",
                f"--policy.tiny_patch_size={a.tiny_patch_size}",
                f"--policy.dtype={a.dtype}",
                f"--policy.device={a.device}",
                f"--policy.lora_rank={a.lora_rank}",
                "--policy.push_to_hub=false",
                f"--policy.optimizer_lr={a.lr}",
                f"--policy.scheduler_decay_steps={a.steps}",
                f"--policy.scheduler_warmup_steps={min(a.warmup_steps, a.steps)}",
                f"--policy.action_input_noise_bins={a.action_input_noise_bins}",
                f"--policy.focal_gamma={a.focal_gamma}",
                f"--policy.normalization_mapping={json.dumps(normalization_mapping(a.action_normalization))}",
                *flags,
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={self.demos}",
                f"--batch_size={a.batch_size}",
                f"--steps={a.steps}",
                f"--save_freq={a.steps}",
                f"--log_freq={max(1, a.steps // 20)}",
                f"--num_workers={a.num_workers}",
                f"--seed={a.seed}",
                f"--output_dir={folder}",
            ],
            self.out / "logs" / f"train_{slug(variant)}.log",
        )
        record.write_text(json.dumps({"train_s": seconds}))
        return seconds

    # ------------------------------------------------------------------------- 4. open loop

    def open_loop(self, variant: str) -> dict:
        """On the training frames: action-token accuracy with teacher forcing (as in training); on each
        episode's first frame, the probability of its least likely target token (the arm starts at the
        same pose in every layout, so only the objects tell those frames apart, and the episode hinges on
        that token: under 0.5 another token may win it), with that token and the text before it; and
        greedy generation from the prompt alone (as in closed loop, `_greedy`)."""
        cached = self.out / "open_loop" / f"{slug(variant)}.json"
        if cached.exists():
            return json.loads(cached.read_text())
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot.utils.collate import lerobot_collate_fn

        from lerobot_emma.modeling_emma import EmmaPolicy

        checkpoint = self.checkpoint(variant)
        policy = EmmaPolicy.from_pretrained(checkpoint).eval()
        if self.args.max_new_tokens:  # the evaluation's generation budget
            policy.config.max_new_tokens = self.args.max_new_tokens
        pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
        meta = LeRobotDataset(REPO_ID, root=self.demos).meta
        delta = resolve_delta_timestamps(policy.config, meta)
        dataset = LeRobotDataset(REPO_ID, root=self.demos, delta_timestamps=delta)
        loader = torch.utils.data.DataLoader(dataset, batch_size=32, collate_fn=lerobot_collate_fn)
        correct = total = 0.0
        weakest = {}  # episode -> the probability of its first frame's least likely target token
        weakest_token = {}  # episode -> [the text before that token, the token]
        with torch.no_grad():
            for batch in progress(loader, desc=f"open loop {variant}", unit="batch"):
                processed = pre(batch)
                token_loss, stats = policy.forward(processed, reduction="token")  # [B, L - 1]
                n_action = int(processed[ACTION_MASK].sum())
                correct += stats["action_accuracy"] * n_action
                total += n_action
                # the answer's tokens only (ECoT's label mask also trains its prompt)
                answer = torch.arange(1, token_loss.shape[1] + 1)[None] >= processed[PROMPT_LENGTH][:, None]
                worst = token_loss.masked_fill(~answer, 0.0).max(1)
                for row in (batch["frame_index"] == 0).nonzero().flatten().tolist():
                    episode, position = int(batch["episode_index"][row]), int(worst.indices[row])
                    weakest[episode] = float(torch.exp(-worst.values[row]))
                    weakest_token[episode] = token_in_context(
                        policy.tokenizer, processed[INPUT_IDS][row, 1:], position
                    )
            result = {
                "action_accuracy": correct / total,
                "first_frame_p": weakest,
                "first_frame_token": weakest_token,
                **self._greedy(policy, pre, dataset),
            }
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.write_text(json.dumps(result))
        return result

    def _greedy(self, policy, pre, dataset) -> dict:
        """Greedy generation on every training frame from its prompt alone (the frame's targets are cut
        off), as the policy acts in closed loop: the share of frames whose action is the demonstration's
        (every bin), the first frame of each episode where it is not (None: none), and for the reasoning
        formats how often the generated text parsed completely. A policy that reproduces every frame of a
        demonstration reproduces the demonstration in the (deterministic) simulator. Frames go in batches
        of `--eval-batch-size`, as `lerobot-eval` batches its envs."""
        from lerobot.utils.collate import lerobot_collate_fn

        from lerobot_emma.reasoning.gripper_conventions import transform_gripper

        tokens = policy.action_tokenizer
        exact, parsed, first_miss = 0, 0, {}
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=self.args.eval_batch_size, collate_fn=lerobot_collate_fn
        )
        for raw in progress(loader, desc="greedy", unit="batch"):
            batch = pre(raw)
            policy.reset()
            actions = policy.select_action(batch).cpu()  # [B, 7]
            for row, action in enumerate(actions):
                label_ids = batch[INPUT_IDS][row][batch[ACTION_MASK][row]][:ACTION_DIM]
                wanted = transform_gripper(tokens.decode(label_ids), policy.config.gripper_transform)
                hit = bool(torch.allclose(action, wanted.float(), atol=1e-4))
                exact += hit
                parsed += policy.last_reasoning[row].complete
                episode, frame = int(raw["episode_index"][row]), int(raw["frame_index"][row])
                first_miss.setdefault(episode, None)
                if not hit and first_miss[episode] is None:
                    first_miss[episode] = frame
        reasoning = policy.config.cot_format != "openvla"
        return {
            "greedy_exact": exact / len(dataset),
            "first_miss": first_miss,
            "parse_rate": parsed / len(dataset) if reasoning else None,
        }

    # ------------------------------------------------------------------------------ 5. eval

    def evaluate(
        self, variant: str, layout_ids: list[int], weights: str | None = None, flags: list[str] | None = None
    ) -> dict:
        """`lerobot-eval` on `layout_ids` (one call per consecutive run); per-layout success and timing.
        `weights`: the variant whose checkpoint is evaluated (default: `variant`), with `flags` added."""
        folder = self.out / "eval" / slug(variant) / layouts_label(layout_ids).replace(",", "_")
        successes: dict[int, bool] = {}
        seconds = 0.0
        for first, count in runs(layout_ids):
            part = folder / f"seed{first}_n{count}"
            info_file = part / "eval_info.json"
            if not info_file.exists():
                shutil.rmtree(part, ignore_errors=True)
                print(f"[eval] {variant}: lerobot-eval on layouts {first}..{first + count - 1}")
                self.run(
                    [
                        self.bin("lerobot-eval"),
                        f"--policy.path={self.checkpoint(weights or variant)}",
                        f"--policy.device={self.args.device}",
                        "--env.type=simpler_bridge",
                        f"--env.task={self.args.task}",
                        f"--eval.n_episodes={count}",
                        f"--eval.batch_size={min(self.args.eval_batch_size, count)}",
                        "--eval.use_async_envs=false",
                        f"--seed={first}",
                        f"--output_dir={part}",
                        *self.eval_overrides(),
                        *(flags or []),
                    ],
                    self.out / "logs" / f"eval_{slug(variant)}_{first}_{count}.log",
                )
            info = json.loads(info_file.read_text())
            overall = info["overall"]
            flags = info["per_task"][0]["metrics"]["successes"]
            successes.update({first + i: bool(ok) for i, ok in enumerate(flags)})
            seconds += overall["eval_s"]
        return {"successes": successes, "eval_s": seconds, "s_per_episode": seconds / len(layout_ids)}

    def eval_overrides(self) -> list[str]:
        flags = []
        if self.args.episode_length:
            flags.append(f"--env.episode_length={self.args.episode_length}")
        if self.args.max_new_tokens:
            flags.append(f"--policy.max_new_tokens={self.args.max_new_tokens}")
        return flags

    # ----------------------------------------------------------------------- 2. references

    def references(self, layout_ids: list[int]) -> dict[str, dict[int, bool]]:
        cached = self.out / "references" / f"{layouts_label(layout_ids).replace(',', '_')}.json"
        if cached.exists():
            return {k: {int(s): v for s, v in d.items()} for k, d in json.loads(cached.read_text()).items()}
        from lerobot_emma.envs import SimplerBridgeEnvConfig
        from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv

        env_cfg = SimplerBridgeEnvConfig(task=self.args.task, episode_length=self.args.episode_length or None)
        env = SimplerBridgeEnv(**env_cfg.env_kwargs)
        quantised = QuantisedExpert(
            PolicyGrid.from_dataset(self.demos, self.args.n_action_bins, self.args.action_normalization)
        )
        tokens = f"expert, {self.args.action_normalization} + {self.args.n_action_bins}-bin tokens"
        result: dict[str, dict[int, bool]] = {"expert": {}, tokens: {}}
        try:
            for seed in progress(layout_ids, desc="reference rollouts", unit="layout"):
                result["expert"][seed] = rollout(env, ExpertActor(), seed, env_cfg.episode_length).success
                quantised_run = rollout(env, quantised, seed, env_cfg.episode_length)
                result[tokens][seed] = quantised_run.success
        finally:
            env.close()
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.write_text(json.dumps(result))
        return result


@dataclass(frozen=True)
class PolicyGrid:
    """What the env gets when a policy predicts an action exactly: the real preprocessor's action steps
    (raw gripper aside, normalisation with a dataset's statistics, clip), the action-token bins and back to
    their centres, the real postprocessor's (unnormalisation, gripper as predicted)."""

    to_model: list
    to_env: list
    action_tokenizer: Any
    name: str

    @classmethod
    def from_dataset(cls, root: Path, n_bins: int, action_mode: str) -> PolicyGrid:
        from lerobot.configs import NormalizationMode
        from lerobot.datasets import LeRobotDataset
        from lerobot.processor import NormalizerProcessorStep, UnnormalizerProcessorStep
        from lerobot.utils.feature_utils import dataset_to_policy_features

        from lerobot_emma import processor_emma as emma
        from lerobot_emma.configuration_emma import EmmaConfig
        from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer

        meta = LeRobotDataset(REPO_ID, root=root).meta
        mapping = {k: NormalizationMode(v) for k, v in normalization_mapping(action_mode).items()}
        config = EmmaConfig(
            backbone="tiny",
            device="cpu",
            dtype="float32",
            n_action_bins=n_bins,
            normalization_mapping=mapping,
        )
        config.output_features = {"action": dataset_to_policy_features(meta.features)["action"]}
        pre, post = emma.make_emma_pre_post_processors(config, dataset_stats=meta.stats)
        model_side = (emma.EmmaStashGripperStep, NormalizerProcessorStep, emma.EmmaClampActionStep)
        env_side = (emma.EmmaStashGripperStep, UnnormalizerProcessorStep, emma.EmmaGripperPassthroughStep)
        return cls(
            [step for step in pre.steps if isinstance(step, model_side)],
            [step for step in post.steps if isinstance(step, env_side)],
            ActionTokenizer(vocab_size=32000, n_bins=n_bins),
            f"{action_mode} + {n_bins}-bin action tokens of {root.name}",
        )

    def __call__(self, action: np.ndarray) -> np.ndarray:
        normalised = _through(self.to_model, torch.as_tensor(action, dtype=torch.float32)[None])
        centres = self.action_tokenizer.decode(self.action_tokenizer.encode(normalised))
        return _through(self.to_env, centres)[0].numpy().astype(np.float32)

    def __str__(self) -> str:
        return self.name


class QuantisedExpert(ExpertActor):
    """The scripted expert whose every action goes the way a policy's does (`PolicyGrid`). The expert
    keeps aiming from its own commands, as a policy that predicts the demonstrated action for what it sees
    would."""

    def __init__(self, grid: PolicyGrid) -> None:
        super().__init__()
        self.grid = grid

    def executed(self, action: np.ndarray) -> np.ndarray:
        return self.grid(action)


def same_grid(first: Path, second: Path, skipped: list) -> None:
    """Stop unless the two recordings' action statistics (hence the policy's grid) are the same: a
    replay on the grid that failed drops its episode, and with it maybe an extreme action."""
    from lerobot.datasets import LeRobotDataset

    a, b = (LeRobotDataset(REPO_ID, root=root).meta.stats["action"] for root in (first, second))
    if not all(np.array_equal(a[key], b[key]) for key in ("min", "max", "q01", "q99")):
        raise SystemExit(
            f"sim_study: the demos replayed on the action grid ({second}) have other action statistics "
            f"than the recording that defines the grid ({first}); skipped on the grid: {skipped}. "
            "Use --replay-actions recorded, or other seeds."
        )


def _through(steps: list, action: torch.Tensor) -> torch.Tensor:
    """Run processor steps on a transition that holds only an action."""
    from lerobot.processor import TransitionKey
    from lerobot.processor.converters import create_transition

    transition = create_transition(observation={}, action=action)
    for step in steps:
        transition = step(transition)
    return transition[TransitionKey.ACTION]


def token_in_context(tokenizer: Any, targets: torch.Tensor, position: int, before: int = 6) -> list[str]:
    """[the `before` tokens' text before `targets[position]`, that token's text]: which decision a weak
    token is (a digit of NEXT GRIPPER, a direction word, an action bin) without the whole sequence."""
    context = tokenizer.decode(targets[max(0, position - before) : position].tolist())
    return [context, tokenizer.decode([int(targets[position])])]


def layouts_label(layout_ids: list[int]) -> str:
    return ",".join(f"{a}-{a + n - 1}" if n > 1 else str(a) for a, n in runs(layout_ids))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--out", default="outputs/sim_study", help="folder of every stage's output (resumes from it)")
    add("--task", default="put_carrot_on_plate", help="simpler_bridge task")
    add("--train-layouts", default="0-23", help="layouts demonstrated and trained on, e.g. 0-17")
    add("--eval-layouts", default="", help="held-out layouts also evaluated, e.g. 18-23")
    add("--demos-per-layout", type=int, default=1, help="the first clean, the repeats perturbed (below)")
    add("--start-offset", type=float, default=0.0, help="the repeats start up to this far (m) off home")
    add("--start-yaw", type=float, default=0.0, help="... and turned by up to this (rad)")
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
    add("--seed", type=int, default=1000)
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
    add("--episode-length", type=int, default=0, help="eval step limit; 0 = the task's (60)")
    add("--max-new-tokens", type=int, default=0, help="eval generation budget; 0 = the policy's (512)")
    add("--record", action="store_true", help="write the table to docs/benchmarks.md and the chart PNG")
    args = parser.parse_args()

    from lerobot_emma.envs.maniskill_bridge import SimSetupError, check_sim_setup

    try:
        check_sim_setup()
    except SimSetupError as error:
        print(f"sim_study: {error}", file=sys.stderr)
        return 1
    study = Study(args)
    variants = {**VARIANTS, **(ECOT if args.ecot else {}), **(ABLATIONS if args.ablations else {})}
    inference = dict(INFERENCE_VARIANTS if args.refresh_variants or args.variants else {})
    if args.variants:
        wanted = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in wanted if v not in variants and v not in inference]
        if unknown:
            raise SystemExit(f"unknown variants {unknown}; choose from {[*variants, *inference]}")
        inference = {v: inference[v] for v in wanted if v in inference}
        variants = {v: variants[v] for v in wanted if v in variants}
    train_ids, held_out = layouts(args.train_layouts), layouts(args.eval_layouts)
    layout_sets = {"train": train_ids, **({"held-out": held_out} if held_out else {})}

    study.record()
    rows = []
    for set_name, ids in layout_sets.items():
        for name, successes in study.references(ids).items():
            rows.append({"variant": name, "layouts": set_name, "successes": successes})
    for variant, flags in variants.items():
        train_s = study.train(variant, flags)
        loop = study.open_loop(variant)
        for set_name, ids in layout_sets.items():
            result = study.evaluate(variant, ids)
            rows.append({"variant": variant, "layouts": set_name, "train_s": train_s, **loop, **result})
    for variant, (weights, flags) in inference.items():
        study.train(weights, VARIANTS[weights])  # kept when it exists
        for set_name, ids in layout_sets.items():
            result = study.evaluate(variant, ids, weights, flags)
            rows.append({"variant": variant, "layouts": set_name, "weights": weights, **result})
    summary = {"args": vars(args), "rows": rows}
    (study.out / "study.json").write_text(json.dumps(summary, indent=2, default=str))
    publish(table(args, rows, layout_sets), "sim_study", record=args.record)
    if args.record:
        chart(rows, IMG)
        print(f"chart: {IMG}")
    return 0


def table(args: argparse.Namespace, rows: list[dict], layout_sets: dict[str, list[int]]) -> str:
    """The docs/benchmarks.md section."""
    sets = ", ".join(f"{name} {layouts_label(ids)}" for name, ids in layout_sets.items())
    layers = (
        f" with {args.tiny_layers} decoder layers and {args.tiny_patch_size}-px patches"
        if args.backbone == "tiny"
        else ""
    )
    lines = [
        "## Closed-loop study in the Bridge sim (`scripts/sim_study.py`)",
        "",
        f"- date: {dt.date.today()}; machine: {machine(args.device)}",
        f"- command: `python scripts/sim_study.py {' '.join(sys.argv[1:])}`",
        f"- task `{args.task}`; layouts: {sets}; {args.demos_per_layout} demos per training layout "
        "(no-op frames dropped, the rest replayed without the waits; DART noise std "
        f"{args.action_noise} m on the repeats; the repeats start up to {args.start_offset} m and "
        f"{args.start_yaw} rad off the home pose), PNG frames; segments from "
        f"{SEGMENT_SOURCES[args.segments]}; actions scaled by {args.action_normalization}",
        f"- training: `lerobot-train`, backbone `{args.backbone}`{layers} ({args.dtype}, lora_rank "
        f"{args.lora_rank}), {args.steps} steps of batch {args.batch_size}, lr {args.lr} cosine to 1e-5 "
        "after "
        f"{args.warmup_steps} warm-up steps, action-input noise {args.action_input_noise_bins} bins, "
        f"{f'token losses focal-weighted (gamma {args.focal_gamma}), ' if args.focal_gamma else ''}seed "
        f"{args.seed}; eval: `lerobot-eval --env.type=simpler_bridge`, batch {args.eval_batch_size}, one "
        "episode per layout (seed = layout)",
        "",
        "| variant | layouts | success | action-token accuracy, teacher-forced | greedy actions exact | "
        "generations parsed | training | eval s/episode |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        wins, n = sum(row["successes"].values()), len(row["successes"])
        accuracy = f"{row['action_accuracy']:.1%}" if "action_accuracy" in row else "-"
        greedy = f"{row['greedy_exact']:.1%}" if "greedy_exact" in row else "-"
        parse = f"{row['parse_rate']:.0%}" if row.get("parse_rate") is not None else "-"
        train = f"{row['train_s'] / 60:.1f} min" if "train_s" in row else "-"
        eval_s = f"{row['s_per_episode']:.1f}" if "s_per_episode" in row else "-"
        lines.append(
            f"| {row['variant']} | {row['layouts']} | {wins}/{n} ({wins / n:.0%}) | {accuracy} | {greedy} | "
            f"{parse} | {train} | {eval_s} |"
        )
    failed = {
        row["variant"]: [k for k, ok in row["successes"].items() if not ok]
        for row in rows
        if row["layouts"] == "train"
    }
    misses = {
        row["variant"]: [row["first_miss"][k] for k in sorted(row["first_miss"], key=int)]
        for row in rows
        if row["layouts"] == "train" and "first_miss" in row
    }
    margins = {
        row["variant"]: sorted(row["first_frame_p"].values())
        for row in rows
        if row["layouts"] == "train" and "first_frame_p" in row
    }
    reused = {row["variant"]: row["weights"] for row in rows if "weights" in row}
    if reused:
        lines += [
            "",
            "Evaluated on another variant's weights (inference settings only, so no training or open-loop "
            "columns): "
            + "; ".join(
                f"{v}: {w}'s checkpoint with {' '.join(INFERENCE_VARIANTS[v][1])}" for v, w in reused.items()
            ),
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


def chart(rows: list[dict], path: Path) -> None:
    """Bar chart of the success rates, one bar per variant and layout set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{textwrap.fill(r['variant'], 16)}\n({r['layouts']})" for r in rows]
    rates = [100 * sum(r["successes"].values()) / len(r["successes"]) for r in rows]
    colours = ["#999999" if "expert" in r["variant"] else "#3b75af" for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(rows)), 4))
    bars = ax.bar(range(len(rows)), rates, color=colours)
    for bar, rate in zip(bars, rates, strict=True):
        ax.text(bar.get_x() + bar.get_width() / 2, rate + 1, f"{rate:.0f}%", ha="center", fontsize=9)
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("closed-loop success (%)")
    ax.set_title("lerobot-eval, simpler_bridge (grey: scripted-expert references)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
