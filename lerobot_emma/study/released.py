"""`emma-eval-released`: a released checkpoint zero-shot, as its authors run it, with `lerobot-eval`.

    emma-eval-released --checkpoint=declare-lab/Emma-X --preset=emma_x_release
    emma-eval-released --checkpoint=openvla/openvla-7b --preset=openvla_release
    emma-eval-released --checkpoint=openvla/openvla-7b-finetuned-libero-spatial \\
        --preset=openvla_libero_release --suite=libero_spatial

1. `emma-export-base --backbone=<checkpoint> --policy.preset=<preset>` writes a LeRobot checkpoint whose
   post-processor un-normalises with the checkpoint's own `norm_stats` (its LIBERO key: `<suite>_no_noops`).
2. `lerobot-eval` runs it on every task: the four SimplerEnv-Bridge tasks on our ManiSkill3 twins
   (`--env.type=simpler_bridge`, 24 layouts each, as SimplerEnv's visual-matching protocol), or the ten
   tasks of a LIBERO suite (50 episodes each, OpenVLA's protocol).
3. `results.json` and `results.md` (in `--out`) hold the success per task beside the published numbers.

It needs the weights and a GPU (`--device=cuda`); on a CPU it runs end to end with a tiny random checkpoint
in the released layout (tests/envs/test_eval_released.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

BRIDGE_TASKS = (
    "put_spoon_on_towel",
    "put_carrot_on_plate",
    "stack_green_block_on_yellow_block",
    "put_eggplant_in_basket",
)
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
LIBERO_FLAGS = (
    "--env.obs_type=pixels",
    "--env.camera_name=agentview_image",
    "--env.observation_height=256",  # OpenVLA's LIBERO script renders 256 px, then resizes to 224
    "--env.observation_width=256",
)
# Published success rates (%), each with its source. SimplerEnv's simulated numbers for Octo and OpenVLA
# are in papers this machine cannot read; the real-robot numbers SimplerEnv pairs with its twins are in
# its own code (`tools/calc_metrics_evaluation_videos.py`, `real_success_dict`, 24 trials a task).
PUBLISHED = {
    "bridge": {
        "source": "the real WidowX runs SimplerEnv pairs with its twins (Li et al. 2024, arXiv:2405.05941; "
        "its `tools/calc_metrics_evaluation_videos.py`), not simulation",
        "columns": ("RT-1-X", "Octo-Base", "Octo-Small"),
        "rows": {
            "put_spoon_on_towel": (0.0, 33.3, 41.7),
            "put_carrot_on_plate": (0.0, 25.0, 8.3),
            "stack_green_block_on_yellow_block": (0.0, 0.0, 12.5),
            "put_eggplant_in_basket": (0.0, 25.0, 40.0),
        },
    },
    "libero": {
        "source": "OpenVLA (Kim et al. 2024, arXiv:2406.09246), README: 3 seeds x 500 rollouts per suite",
        "columns": ("OpenVLA fine-tuned", "Octo fine-tuned", "Diffusion Policy"),
        "rows": {
            "libero_spatial": (84.7, 78.9, 78.3),
            "libero_object": (88.4, 85.7, 92.5),
            "libero_goal": (79.2, 84.6, 68.3),
            "libero_10": (53.7, 51.1, 50.5),
        },
    },
}


def export(args: argparse.Namespace, base: Path) -> None:
    flags = [f"--backbone={args.checkpoint}", f"--output_dir={base}", "--overwrite=true"]
    flags += [f"--policy.preset={args.preset}", f"--policy.device={args.device}", *args.policy_flag]
    if args.suite in LIBERO_SUITES and not any(f.startswith("--policy.unnorm_key") for f in args.policy_flag):
        flags.append(f"--policy.unnorm_key={args.suite}_no_noops")
    run([sys.executable, "-m", "lerobot_emma.policy.export_base", *flags])


def run(command: list[str]) -> None:
    print("+", " ".join(command), flush=True)
    result = subprocess.run(command, stdin=subprocess.DEVNULL, env={**os.environ})
    if result.returncode:
        raise SystemExit(f"emma-eval-released: the command above failed (exit {result.returncode})")


def evaluate(args: argparse.Namespace, base: Path, task: str, out: Path) -> dict:
    """One `lerobot-eval` run; its success per episode."""
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={base}"]  # lerobot-eval
    command += [f"--output_dir={out}", f"--eval.n_episodes={args.episodes}", "--eval.batch_size=1"]
    command += [f"--policy.device={args.device}", *args.eval_flag]
    if args.suite == "bridge":
        command += ["--env.type=simpler_bridge", f"--env.task={task}"]
    else:
        command += [
            "--env.type=libero",
            f"--env.task={args.suite}",
            f"--env.task_ids=[{task}]",
            *LIBERO_FLAGS,
        ]
    run(command)
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    episodes = int(overall["n_episodes"])
    return {"task": task, "episodes": episodes, "successes": round(overall["pc_success"] * episodes / 100)}


def table(args: argparse.Namespace, results: list[dict]) -> str:
    """Our success per task beside the published numbers (by task for Bridge, by suite for LIBERO)."""
    published = PUBLISHED["bridge" if args.suite == "bridge" else "libero"]
    header = f"| task | {args.checkpoint} ({args.preset}) | " + " | ".join(published["columns"]) + " |"
    lines = [header, "|" + "---|" * (2 + len(published["columns"]))]
    for result in results:
        ours = f"{result['successes']}/{result['episodes']}"
        row = published["rows"].get(result["task"] if args.suite == "bridge" else args.suite, ())
        lines.append(f"| {result['task']} | {ours} | " + " | ".join(f"{v:.1f}" for v in row) + " |")
    return "\n".join([*lines, "", f"Published: {published['source']}."])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="emma-eval-released", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="Hub id or folder in the HF OpenVLA layout")
    parser.add_argument(
        "--preset", required=True, choices=("emma_x_release", "openvla_release", "openvla_libero_release")
    )
    parser.add_argument("--suite", default="bridge", choices=("bridge", *LIBERO_SUITES))
    parser.add_argument("--tasks", nargs="*", help="a subset (Bridge task names, LIBERO task ids)")
    parser.add_argument("--episodes", type=int, help="per task (default: 24 Bridge layouts, 50 LIBERO)")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", type=Path, help="default outputs/eval_released/<checkpoint>-<suite>")
    parser.add_argument("--policy_flag", action="append", default=[], help="extra emma-export-base flag")
    parser.add_argument("--eval_flag", action="append", default=[], help="extra lerobot-eval flag")
    args = parser.parse_args(argv)
    args.episodes = args.episodes or (24 if args.suite == "bridge" else 50)
    tasks = args.tasks or (BRIDGE_TASKS if args.suite == "bridge" else [str(i) for i in range(10)])
    out = args.out or Path("outputs/eval_released") / f"{Path(args.checkpoint).name}-{args.suite}"
    export(args, out / "base")
    results = [evaluate(args, out / "base", task, out / f"eval-{task}") for task in tasks]
    record = {"args": vars(args) | {"out": out}, "results": results}
    (out / "results.json").write_text(json.dumps(record, indent=1, default=str))
    text = table(args, results)
    (out / "results.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
