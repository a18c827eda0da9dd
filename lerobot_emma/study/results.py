"""The study's result cells and their aggregation across seeds.

A cell is one (variant, training seed) of one setting: its rows, one per layout set (success per layout,
the open-loop figures, the first-frame margins, the training time), the command and the commit. Cells
are small JSON files under `<results>/<setting id>/` (with `--record`: `docs/results/`, committed),
written atomically as each finishes, so a study spread over sessions keeps what each measured. The setting
is every flag that decides a result except the seed and the choice of variants; its id names its folder,
and `setting.json` there says what it is. Tables are made from whatever cells the folder holds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import lerobot_emma
from lerobot_emma.study.common import slug
from lerobot_emma.utils.files import write_text_atomically

# flags that choose what runs, or where it is written, not what a cell measures
NOT_SETTING = {
    "seeds",
    "variants",
    "ecot",
    "ablations",
    "refresh_variants",
    "stale_reasoning",
    "out",
    "record",
    "docs",
    "eval_workers",
}
Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def setting(args: argparse.Namespace) -> dict:
    """The flags that decide a cell's numbers, all of them (for `setting.json` and each cell)."""
    return {key: value for key, value in sorted(vars(args).items()) if key not in NOT_SETTING}


def changed(args: argparse.Namespace) -> dict:
    """The setting's flags that differ from their defaults."""
    from lerobot_emma.study.cli import parse_args  # the defaults (cli imports this module)

    defaults = setting(parse_args([]))
    return {key: value for key, value in setting(args).items() if defaults.get(key) != value}


def setting_id(args: argparse.Namespace) -> str:
    """`<task>-<8 hex>` of the setting's flags that differ from their defaults: equal settings share a
    folder, and a flag added later (at its default) leaves the cells recorded before it where they are."""
    digest = hashlib.sha256(json.dumps(changed(args), sort_keys=True, default=str).encode()).hexdigest()
    return f"{args.task}-{digest[:8]}"


def commit() -> str:
    """The git commit of the code that ran (`+dirty` with uncommitted changes to tracked files), else the
    package version."""
    where = Path(lerobot_emma.__file__).parent
    try:
        head = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        )
    except OSError:
        return f"lerobot_emma {lerobot_emma.__version__}"
    if head.returncode:
        return f"lerobot_emma {lerobot_emma.__version__}"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def cell_name(cell: dict) -> str:
    """`emma_x_seed1000`; a reference row (no training seed): `expert_MIN_MAX_256_bin_tokens`."""
    name = re.sub(r"[^A-Za-z0-9]+", "_", slug(cell["variant"])).strip("_")
    return name + ("" if cell["seed"] is None else f"_seed{cell['seed']}")


def write_cell(folder: Path, cell: dict, args: argparse.Namespace) -> Path:
    """`<folder>/<cell name>.json`, atomically, with `setting.json` beside it; left as it is when it
    already holds these rows."""
    about = folder / "setting.json"
    if not about.exists():
        _write(about, {"setting": setting(args), "id": setting_id(args)})
    path = folder / f"{cell_name(cell)}.json"
    rows = json.loads(json.dumps(cell["rows"], default=str))
    if path.exists() and json.loads(path.read_text()).get("rows") == rows:
        return path  # a rerun that measured nothing new keeps the command and commit that measured it
    record = {**cell, "rows": rows, "setting": setting(args)}
    record |= {"command": " ".join(["emma-sim-study", *sys.argv[1:]]), "commit": commit()}
    _write(path, record)
    return path


def _write(path: Path, data: dict) -> None:
    write_text_atomically(path, json.dumps(data, indent=1, default=str) + "\n")


def read_cells(folder: Path, args: argparse.Namespace) -> list[dict]:
    """Every cell in `folder` (not `setting.json`) made with the setting of `args`, by name. A cell made
    with another (a default changed since) is left out with a line naming what differs; an unreadable
    file stops with its path."""
    cells, current = [], setting(args)
    for path in sorted(folder.glob("*.json")):
        if path.name == "setting.json":
            continue
        try:
            cell = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise SystemExit(
                f"emma-sim-study: result cell {path} is not JSON ({error}); remove or fix it"
            ) from None
        differs = {
            key: value for key, value in cell.get("setting", {}).items() if current.get(key, value) != value
        }
        if differs:
            print(f"emma-sim-study: {path.name} left out: made with {differs}")
            continue
        cells.append(cell)
    return cells


def wilson(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a success rate: unlike the normal approximation it stays inside [0, 1]
    and is not empty at 0/n or n/n."""
    if trials <= 0:
        raise ValueError(f"a success rate needs trials, got {trials}")
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends: centre - half is
    high = 1.0 if successes == trials else min(1.0, centre + half)  # 0 (1) there up to float rounding
    return low, high


def pooled(cells: list[dict]) -> list[dict]:
    """Per (variant, layout set), in the order first seen: each seed's successes out of its layouts, the
    mean and range of the per-seed rates, and the pooled rate with its 95 % Wilson interval."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in (row for cell in cells for row in cell["rows"]):
        successes = row["successes"].values()
        groups.setdefault((row["variant"], row["layouts"]), []).append(
            {"seed": row.get("seed"), "wins": sum(map(bool, successes)), "n": len(successes)}
        )
    rows = []
    for (variant, layouts), runs in groups.items():
        runs.sort(key=lambda run: (run["seed"] is None, run["seed"] or 0))
        wins, trials = sum(run["wins"] for run in runs), sum(run["n"] for run in runs)
        rates = [run["wins"] / run["n"] for run in runs]
        rows.append(
            {
                "variant": variant,
                "layouts": layouts,
                "runs": runs,
                "mean": sum(rates) / len(rates),
                "range": (min(run["wins"] for run in runs), max(run["wins"] for run in runs)),
                "pooled": (wins, trials),
                "interval": wilson(wins, trials),
            }
        )
    return rows
