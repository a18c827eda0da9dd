"""Benchmark: the scripted expert's success rate, and the simulator's speed, on the ManiSkill3 Bridge twins.

    python scripts/bench_expert.py [--tasks put_carrot_on_plate ...] [--seeds 24] [--start-seed 0]
                                   [--no-record]

Each seed is a layout (seed = `episode_id`, as in SimplerEnv's ManiSkill3 evaluation; 24 covers every layout
of the carrot, spoon and cube tasks). An episode runs until the expert is done or the task's step limit,
acting only through Bridge 7-D actions; success is the task's own check at the last step. Steps/s counts
env steps (physics, rendering, the wrapper's conversions and the expert) over the rollouts' wall time,
without building the env. Needs the simulator set up (`make sim-setup`, `source .sim/env.sh`). Rewrites
the `bench_expert` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import sys
import time

from benchlib import machine, publish

from lerobot_emma.envs import TASKS, SimplerBridgeEnvConfig
from lerobot_emma.envs.maniskill_bridge import SimplerBridgeEnv, SimSetupError, check_sim_setup
from lerobot_emma.envs.recorder import ExpertActor, rollout
from lerobot_emma.utils.progress import progress

STAND_INS = {
    "put_eggplant_in_basket": "stand-in assets: untextured eggplant, box-collider sink (see PROVENANCE.md)"
}


def bench_task(task: str, seeds: list[int]) -> dict:
    """Success count, steps and timing of the expert over `seeds` on one task."""
    env_cfg = SimplerBridgeEnvConfig(task=task, terminate_on_success=False)
    started = time.perf_counter()
    env = SimplerBridgeEnv(**env_cfg.env_kwargs)
    env.reset(seed=seeds[0])  # builds the ManiSkill env, outside the timed rollouts
    build_s = time.perf_counter() - started
    successes, steps, rollout_s = 0, 0, 0.0
    try:
        for seed in progress(seeds, desc=task, unit="episode"):
            started = time.perf_counter()
            result = rollout(env, ExpertActor(), seed, env_cfg.episode_length)
            rollout_s += time.perf_counter() - started
            successes += result.success
            steps += len(result.episode)
    finally:
        env.close()
    return {
        "task": task,
        "env_id": env_cfg.env_id,
        "seeds": len(seeds),
        "successes": successes,
        "mean_steps": steps / len(seeds),
        "steps_per_s": steps / rollout_s,
        "build_s": build_s,
    }


def goal_met(results: list[dict]) -> bool:
    """>= 80 % success on every task with faithful assets."""
    return all(r["successes"] >= 0.8 * r["seeds"] for r in results if r["task"] not in STAND_INS)


def section(results: list[dict], seeds: list[int], command: str) -> str:
    rows = "\n".join(
        f"| {r['task']} | `{r['env_id']}` | {r['seeds']} | {r['successes']}/{r['seeds']} "
        f"({100 * r['successes'] / r['seeds']:.0f} %) | {r['mean_steps']:.1f} | {r['steps_per_s']:.1f} | "
        f"{STAND_INS.get(r['task'], '')} |"
        for r in results
    )
    versions = ", ".join(f"{name} {importlib.metadata.version(name)}" for name in ("mani_skill", "sapien"))
    return (
        "## Scripted expert on the ManiSkill3 Bridge twins (`scripts/bench_expert.py`)\n\n"
        f"- date: {dt.date.today()}; machine: {machine()}, {versions}; CPU physics, CPU rendering (Mesa "
        "lavapipe), 640x480 camera squashed to 256x256\n"
        f"- command: `{command}`\n"
        f"- workload: seeds {seeds[0]}..{seeds[-1]} per task (seed = layout), each episode until the expert "
        "is done or the task's step limit, Bridge 7-D actions only\n\n"
        "| task | ManiSkill id | seeds | success | mean steps | steps/s | note |\n"
        "|---|---|---|---|---|---|---|\n"
        f"{rows}\n\n"
        f"Goal >= 80 % on the tasks with faithful assets: {'met' if goal_met(results) else 'not met'}. "
        f"Building the first env in a process (shaders included) took {results[0]['build_s']:.1f} s; in a "
        "profile, about half of a step went to ManiSkill's green-screen compositing on the CPU."
    )


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seeds", type=int, default=24, help="episodes per task (seeds start-seed..)")
    parser.add_argument("--start-seed", type=int, default=0)
    parser.add_argument("--no-record", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    try:
        check_sim_setup()
    except SimSetupError as error:
        print(f"bench_expert: {error}", file=sys.stderr)
        return 1
    seeds = list(range(args.start_seed, args.start_seed + args.seeds))
    results = [bench_task(task, seeds) for task in args.tasks]
    command = "python scripts/bench_expert.py " + " ".join(sys.argv[1:])
    publish(section(results, seeds, command.strip()), "bench_expert", record=not args.no_record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
