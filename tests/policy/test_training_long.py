"""A longer `lerobot-train` run on the built 25-episode sample: the tiny policy overfits it.

`test_lerobot_train.py` only checks that the loss goes down at all in 20 steps; this checks that the CoT +
action loss falls by a real factor, which catches a wrong label shift, masked-out targets or a learning
rate that never reaches the optimiser. The issue's acceptance figure is measured on a 200-step run (see
the README for the command and the numbers); the test runs a shorter, seeded run with a looser bound so it
stays under ~90 s on 2 CPU cores.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

LOSS = re.compile(r"step:(\d+) .*? loss:([0-9.]+) .*?action_loss:([0-9.]+) cot_loss:([0-9.]+)")
STEPS = 25
LOG_FREQ = 5
LR = 3e-3
MIN_FALL = 1.8  # first / last logged loss (measured: 9.75 at step 5 -> 4.24 at step 25, 2.3x)


def train_command(dataset_root: Path, output: Path, steps: int, lr: float, log_freq: int) -> list[str]:
    """`lerobot-train` on the sample with the tiny backbone, seeded; no checkpoint, only the curve matters."""
    return [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_train",  # what the `lerobot-train` entry point runs
        "--policy.type=emma",
        "--policy.backbone=tiny",
        "--policy.dtype=float32",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--policy.optimizer_lr={lr}",
        "--dataset.repo_id=local/bridge_sample_emma",
        f"--dataset.root={dataset_root}",
        f"--steps={steps}",
        "--batch_size=8",
        "--num_workers=0",
        f"--log_freq={log_freq}",
        "--save_checkpoint=false",
        "--seed=1000",
        f"--output_dir={output}",
    ]


def test_lerobot_train_overfits_the_sample(emma_dataset_root: Path, shared_dir: Path, tmp_path: Path):
    command = train_command(emma_dataset_root, tmp_path / "train", STEPS, LR, LOG_FREQ)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "EMMA_SHARED": str(shared_dir)}
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    rows = [(int(s), float(total), float(a), float(c)) for s, total, a, c in LOSS.findall(log)]
    assert [row[0] for row in rows] == list(range(LOG_FREQ, STEPS + 1, LOG_FREQ)), log[-3000:]
    first, last = rows[0], rows[-1]
    assert first[1] / last[1] >= MIN_FALL, rows
    # Both parts of the target learn, not only the (much longer) reasoning text.
    assert last[2] < first[2] and last[3] < first[3], rows
