"""Stage 5: `lerobot-eval --env.type=simpler_bridge` per variant, one call per consecutive run of layouts
(its seeds are consecutive; seed = layout), each skipped when its `eval_info.json` exists. With
`--eval-workers N` the runs are cut in N pieces evaluated at once (with `--eval-device cpu` beside a GPU
training: the GPU path)."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lerobot_emma.study.common import Study, layouts_label, runs, slug


def evaluate(
    study: Study,
    variant: str,
    layout_ids: list[int],
    weights: str | None = None,
    flags: list[str] | None = None,
) -> dict:
    """`lerobot-eval` on `layout_ids`; per-layout success and timing. `weights`: the variant whose
    checkpoint is evaluated (default: `variant`), with `flags` added."""
    folder = study.run_dir / "eval" / slug(variant) / layouts_label(layout_ids).replace(",", "_")
    parts = [(first, count, folder / f"seed{first}_n{count}") for first, count in chunks(study, layout_ids)]
    missing = [part for part in parts if not (part[2] / "eval_info.json").exists()]
    with ThreadPoolExecutor(max_workers=study.args.eval_workers) as pool:  # each waits on its lerobot-eval
        list(pool.map(lambda part: run_eval(study, variant, *part, weights, flags), missing))
    successes: dict[int, bool] = {}
    seconds = 0.0
    for first, _, part in parts:
        info = json.loads((part / "eval_info.json").read_text())
        episode_successes = info["per_task"][0]["metrics"]["successes"]
        successes.update({first + i: bool(ok) for i, ok in enumerate(episode_successes)})
        seconds += info["overall"]["eval_s"]
    return {"successes": successes, "eval_s": seconds, "s_per_episode": seconds / len(layout_ids)}


def chunks(study: Study, layout_ids: list[int]) -> list[tuple[int, int]]:
    """One (first, count) per `lerobot-eval` call: the consecutive runs of layouts, each cut into
    `--eval-workers` near-equal pieces so that the workers share the episodes."""
    out = []
    for first, count in runs(layout_ids):
        pieces = min(study.args.eval_workers, count)
        sizes = [count // pieces + (i < count % pieces) for i in range(pieces)]
        starts = [first + sum(sizes[:i]) for i in range(pieces)]
        out += list(zip(starts, sizes, strict=True))
    return out


def run_eval(
    study: Study,
    variant: str,
    first: int,
    count: int,
    part: Path,
    weights: str | None,
    flags: list[str] | None,
) -> None:
    """`lerobot-eval` on layouts `first`..`first + count - 1` into `part`."""
    shutil.rmtree(part, ignore_errors=True)
    span = f"{first}..{first + count - 1}"
    print(f"[eval] {variant}, seed {study.train_seed}: lerobot-eval on layouts {span}", flush=True)
    study.run(
        [
            *study.command("lerobot-eval"),
            f"--policy.path={study.checkpoint(weights or variant)}",
            f"--policy.device={study.args.eval_device or study.args.device}",
            "--env.type=simpler_bridge",
            f"--env.task={study.args.task}",
            f"--eval.n_episodes={count}",
            f"--eval.batch_size={min(study.args.eval_batch_size, count)}",
            "--eval.use_async_envs=false",
            f"--seed={first}",
            f"--output_dir={part}",
            *eval_overrides(study),
            *(flags or []),
        ],
        study.run_dir / "logs" / f"eval_{slug(variant)}_{first}_{count}.log",
    )


def eval_overrides(study: Study) -> list[str]:
    """The step limit and generation budget the study sets for every evaluation (0: the defaults)."""
    flags = []
    if study.args.episode_length:
        flags.append(f"--env.episode_length={study.args.episode_length}")
    if study.args.max_new_tokens:
        flags.append(f"--policy.max_new_tokens={study.args.max_new_tokens}")
    return flags
