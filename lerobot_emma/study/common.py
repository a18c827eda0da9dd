"""What every stage of the study shares: its folders, the commands it runs, and the layout arithmetic."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO_ID = "local/sim_study"
SEGMENT_SOURCES = {"phases": "the expert's phases", "hdbscan": "HDBSCAN on the pose"}
# the modules behind the console scripts the stages run
CONSOLE_SCRIPTS = {
    "lerobot-train": "lerobot.scripts.lerobot_train",
    "lerobot-eval": "lerobot.scripts.lerobot_eval",
    "emma-record-expert": "lerobot_emma.envs.recorder",
}


@dataclass
class Study:
    """One study at one training seed: its flags, the folder every stage writes under (`--out`: the demos
    and the references, shared by all seeds) and the seed's own folder (`<out>/seed<seed>`: its training,
    open loop and evaluations)."""

    args: argparse.Namespace
    train_seed: int

    @property
    def out(self) -> Path:
        return Path(self.args.out)

    @property
    def demos(self) -> Path:
        return self.out / "demos"

    @property
    def run_dir(self) -> Path:
        return self.out / f"seed{self.train_seed}"

    @property
    def demo_seeds(self) -> list[int]:
        """Layout l's k-th demo has env seed l + 24 k (lerobot-eval's seed l picks layout l % 24)."""
        train = layouts(self.args.train_layouts)
        return [layout + 24 * k for k in range(self.args.demos_per_layout) for layout in train]

    def checkpoint(self, variant: str) -> Path:
        return self.run_dir / "train" / slug(variant) / "checkpoints" / "last" / "pretrained_model"

    def command(self, name: str) -> list[str]:
        """A console script (`lerobot-train`, `lerobot-eval`, `emma-record-expert`) as this interpreter
        runs it: the same entry point, wherever the environment put its scripts."""
        return [sys.executable, "-m", CONSOLE_SCRIPTS[name]]

    def run(self, command: list[str], log: Path) -> float:
        """Run a stage's command with its output in `log`; the wall time; fail with the log's tail."""
        log.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
        started = time.perf_counter()
        with log.open("w") as handle:
            result = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env, check=False)
        if result.returncode:
            tail = log.read_text()[-3000:]
            raise SystemExit(f"emma-sim-study: `{' '.join(command[:3])} ...` failed (log: {log}):\n{tail}")
        return time.perf_counter() - started


def seeds(spec: str) -> list[int]:
    """'1000,2000' -> [1000, 2000]: the training seeds, in the order given, each once."""
    values = [int(part) for part in spec.split(",") if part.strip()]
    if not values:
        raise SystemExit("--seeds needs at least one seed, e.g. --seeds 1000,2000,3000")
    return list(dict.fromkeys(values))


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


def layouts_label(layout_ids: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2,5'."""
    return ",".join(f"{a}-{a + n - 1}" if n > 1 else str(a) for a, n in runs(layout_ids))


def slug(variant: str) -> str:
    """A variant's folder name: 'emma_x w/o motion plan' -> 'emma_x_wo_motion_plan'."""
    return variant.replace(" ", "_").replace("/", "").replace("-", "_")
