"""Stage 5: `lerobot-eval --env.type=simpler_bridge` per variant, one call per consecutive run of layouts
(its seeds are consecutive; seed = layout), each skipped when its `eval_info.json` exists."""

from __future__ import annotations

import json
import shutil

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
    folder = study.out / "eval" / slug(variant) / layouts_label(layout_ids).replace(",", "_")
    successes: dict[int, bool] = {}
    seconds = 0.0
    for first, count in runs(layout_ids):
        part = folder / f"seed{first}_n{count}"
        info_file = part / "eval_info.json"
        if not info_file.exists():
            shutil.rmtree(part, ignore_errors=True)
            print(f"[eval] {variant}: lerobot-eval on layouts {first}..{first + count - 1}")
            study.run(
                [
                    *study.command("lerobot-eval"),
                    f"--policy.path={study.checkpoint(weights or variant)}",
                    f"--policy.device={study.args.device}",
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
                study.out / "logs" / f"eval_{slug(variant)}_{first}_{count}.log",
            )
        info = json.loads(info_file.read_text())
        episode_successes = info["per_task"][0]["metrics"]["successes"]
        successes.update({first + i: bool(ok) for i, ok in enumerate(episode_successes)})
        seconds += info["overall"]["eval_s"]
    return {"successes": successes, "eval_s": seconds, "s_per_episode": seconds / len(layout_ids)}


def eval_overrides(study: Study) -> list[str]:
    """The step limit and generation budget the study sets for every evaluation (0: the defaults)."""
    flags = []
    if study.args.episode_length:
        flags.append(f"--env.episode_length={study.args.episode_length}")
    if study.args.max_new_tokens:
        flags.append(f"--policy.max_new_tokens={study.args.max_new_tokens}")
    return flags
