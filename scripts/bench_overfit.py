"""Training check: overfit the 25-episode sample with the tiny backbone and report how far the loss falls.

    python scripts/bench_overfit.py [--steps 200] [--lr 1e-3 5e-4] [--no-record]
    python scripts/bench_overfit.py --from-logs run_1e-3.log run_5e-4.log   # parse finished runs instead

Runs `lerobot-train --policy.type=emma --policy.backbone=tiny` on `outputs/datasets/bridge_sample_emma`
(`make demo` builds it) once per learning rate, parses LeRobot's logged losses, and records the table in
the `bench_overfit` section of docs/benchmarks.md. The issue's goal: the loss falls >= 5x in 200 steps.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import subprocess
import sys
from pathlib import Path

from benchlib import machine, publish

ROOT = Path(__file__).resolve().parent.parent
DATASET = ROOT / "outputs" / "datasets" / "bridge_sample_emma"
GOAL = 5.0
STEP = re.compile(r"step:(\d+) .*? loss:([0-9.]+)")
PART = {name: re.compile(rf"step:(\d+) .*? {name}:([0-9.]+)") for name in ("cot_loss", "action_loss")}


def command(lr: str, steps: int) -> list[str]:
    output = ROOT / "outputs" / "train" / f"overfit_{lr}"
    return [
        sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=emma", "--policy.backbone=tiny",
        "--policy.dtype=float32", "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--policy.optimizer_lr={lr}", "--dataset.repo_id=local/bridge_sample_emma",
        f"--dataset.root={DATASET}", f"--steps={steps}", "--batch_size=8",
        "--num_workers=0", "--log_freq=10", "--save_checkpoint=false", "--seed=1000",
        f"--output_dir={output}",
    ]  # fmt: skip


def curve(log: str, pattern: re.Pattern) -> list[tuple[int, float]]:
    return [(int(step), float(value)) for step, value in pattern.findall(log)]


def row(lr: str, log: str) -> str:
    losses = curve(log, STEP)
    if len(losses) < 2:
        raise SystemExit(f"lr {lr}: fewer than two logged losses; did the run fail?\n{log[-2000:]}")
    (first_step, first), (last_step, last) = losses[0], losses[-1]
    parts = {name: curve(log, pattern) for name, pattern in PART.items()}
    fall = {name: f"{v[0][1]:.2f} -> {v[-1][1]:.2f}" if v else "not logged" for name, v in parts.items()}
    verdict = "met" if first / last >= GOAL else "not met"
    return (
        f"| {lr} | {first:.3f} (step {first_step}) | {last:.3f} (step {last_step}) "
        f"| {first / last:.2f}x ({verdict}) | {fall['action_loss']} | {fall['cot_loss']} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--lr", nargs="+", default=["1e-3", "5e-4"], help="learning rates, one run each")
    parser.add_argument("--from-logs", nargs="+", metavar="LR=LOG", help="parse finished runs' logs instead")
    parser.add_argument("--no-record", action="store_true", help="do not rewrite docs/benchmarks.md")
    args = parser.parse_args()
    if args.from_logs:
        logs = {
            lr: Path(path).read_text() for lr, _, path in (item.partition("=") for item in args.from_logs)
        }
    else:
        if not (DATASET / "meta" / "info.json").is_file():
            raise SystemExit(f"no dataset at {DATASET}: run `make demo` first")
        env = {**os.environ, "HF_HUB_OFFLINE": "1"}
        logs = {
            lr: (lambda r: r.stdout + r.stderr)(
                subprocess.run(command(lr, args.steps), capture_output=True, text=True, env=env, check=False)
            )
            for lr in args.lr
        }
    lines = [
        "## Overfitting the sample (`scripts/bench_overfit.py`)",
        "",
        f"- date: {dt.date.today().isoformat()}; machine: {machine()}",
        f"- command: `{' '.join(['python', 'scripts/bench_overfit.py', *sys.argv[1:]])}`; each run is "
        f"`lerobot-train --policy.type=emma --policy.backbone=tiny --steps={args.steps} --batch_size=8 "
        "--seed=1000 --policy.optimizer_lr=<lr>` on the 25 real sample episodes (see the script)",
        "- loss = LeRobot's logged mean over the last 10 steps (CoT + action tokens)",
        "",
        "| lr | first logged loss | last logged loss | fall (goal >= 5x) | action-token loss | CoT loss |",
        "|---|---|---|---|---|---|",
        *[row(lr, log) for lr, log in logs.items()],
    ]
    publish("\n".join(lines), "bench_overfit", record=not args.no_record)


if __name__ == "__main__":
    main()
