"""`emma-build-dataset --executor=local|slurm`: the conversion as a datatrove pipeline.

Three steps, each a datatrove executor with its own completion markers under `logging_dir`, each depending
on the one before:
1. `num_shards` shard tasks (`ShardBuild`): task i builds shard i into `<root>.shards/shard-i-of-N` with the
   resumable builder (`builder.build`), so a task killed mid-way keeps its committed parts;
2. the merge of the shards into `root` (`MergeShards`);
3. with `--push_to_hub`, the upload (`PushDataset`).

Locally the steps run in order from this command, the shard tasks in `workers` processes. On Slurm they are
job arrays chained with `afterok` dependencies, and the command returns once they are submitted. datatrove
skips every task whose completion marker exists, so rerunning the same command redoes only what did not
finish. The annotator's `concurrency` and `requests_per_minute` are budgets for the whole run: each of the
tasks running at once gets its share (`task_annotator`). The pattern is LeRobot's own DROID / Open-X port
(`examples/port_datasets`), written for our builder.
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from datatrove.executor import LocalPipelineExecutor, SlurmPipelineExecutor
from datatrove.pipeline.base import PipelineStep

from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.convert.builder import build, discard, merge, push, release_lookup
from lerobot_emma.convert.config import BuildConfig
from lerobot_emma.convert.report import REPORT

STEPS = ("shards", "merge", "push")


def shards_root(cfg: BuildConfig) -> Path:
    """Where the shard tasks write their datasets: `<root>.shards`."""
    return cfg.root.with_name(cfg.root.name + ".shards")


def logging_root(cfg: BuildConfig) -> Path:
    return cfg.logging_dir or cfg.root.with_name(cfg.root.name + ".datatrove")


def step_logging_dir(cfg: BuildConfig, step: str) -> Path:
    """One folder per step, named after the shard count: another --num_shards is another pipeline."""
    return logging_root(cfg) / f"{step}-of-{cfg.num_shards:05d}"


def concurrent_tasks(cfg: BuildConfig) -> int:
    """How many shard tasks may run at once."""
    return cfg.num_shards if cfg.workers == -1 else min(cfg.workers, cfg.num_shards)


def task_annotator(annotator: AnnotatorConfig, tasks: int) -> AnnotatorConfig:
    """One task's share of the run's VLM budgets when `tasks` tasks run at once (at least one request in
    flight each): N tasks at requests_per_minute / N together stay within the server's limit."""
    rpm = annotator.requests_per_minute
    return replace(
        annotator,
        concurrency=max(1, annotator.concurrency // tasks),
        requests_per_minute=None if rpm is None else rpm / tasks,
    )


def shard_config(cfg: BuildConfig, rank: int, world_size: int) -> BuildConfig:
    """Task `rank`'s build: its shard, resumed, with its share of the annotator's budgets."""
    return replace(
        cfg,
        root=shards_root(cfg),
        num_shards=world_size,
        shard_index=rank,
        executor=None,
        resume=True,
        overwrite=False,
        push_to_hub=False,
        annotator=task_annotator(cfg.annotator, concurrent_tasks(cfg)),
    )


def shard_roots(cfg: BuildConfig) -> list[Path]:
    return [shard_config(cfg, rank, cfg.num_shards).dataset_root for rank in range(cfg.num_shards)]


class _BuildStep(PipelineStep):
    """A pipeline step that carries the run's `BuildConfig` (pickled to every task)."""

    def __init__(self, cfg: BuildConfig) -> None:
        super().__init__()
        self.cfg = cfg


class ShardBuild(_BuildStep):
    """Task `rank` of `world_size`: build shard `rank` (resuming its committed parts)."""

    name, type = "emma shard build", "Builder"

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        summary = build(shard_config(self.cfg, rank, world_size))
        self.stat_update("converted", value=summary.converted)
        self.stat_update("skipped", value=len(summary.skipped))


class MergeShards(_BuildStep):
    """Merge every shard (in shard order) into `root`, with their skip reports."""

    name, type = "emma merge", "Builder"

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        roots = shard_roots(self.cfg)
        unfinished = [root.name for root in roots if not (root / REPORT).exists()]
        if unfinished:
            raise RuntimeError(f"shards not finished, cannot merge: {unfinished}")
        summary = merge(roots, self.cfg.root, self.cfg.repo_id, release_lookup(self.cfg))
        self.stat_update("converted", value=summary.converted)


class PushDataset(_BuildStep):
    """Upload the merged dataset with LeRobot's `push_to_hub`."""

    name, type = "emma push", "Uploader"

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        push(self.cfg.root, self.cfg)


def default_env_command() -> str:
    """`source <venv>/bin/activate` of the environment running this command ('' outside a venv)."""
    activate = Path(sys.prefix) / "bin" / "activate"
    in_venv = sys.prefix != sys.base_prefix and activate.exists()
    return f"source {shlex.quote(str(activate))}" if in_venv else ""


def _absolute(cfg: BuildConfig) -> BuildConfig:
    """Paths resolved here, so tasks started elsewhere (a Slurm node, a spawned worker) find them."""
    return replace(
        cfg,
        root=cfg.root.resolve(),
        data_dir=cfg.data_dir.resolve() if cfg.data_dir else None,
        logging_dir=logging_root(cfg).resolve(),
    )


def executors(cfg: BuildConfig) -> dict[str, LocalPipelineExecutor | SlurmPipelineExecutor]:
    """The pipeline's steps as datatrove executors, each depending on the previous one."""
    pipelines = {"shards": ShardBuild(cfg), "merge": MergeShards(cfg), "push": PushDataset(cfg)}
    made: dict[str, Any] = {}
    for step in STEPS[: 3 if cfg.push_to_hub else 2]:
        tasks = cfg.num_shards if step == "shards" else 1
        common = {
            "pipeline": [pipelines[step]],
            "tasks": tasks,
            "logging_dir": str(step_logging_dir(cfg, step)),
            "depends": made[list(made)[-1]] if made else None,  # the step before
        }
        if cfg.executor == "local":
            made[step] = LocalPipelineExecutor(**common, workers=min(cfg.workers, tasks))
        else:
            slurm = cfg.slurm
            made[step] = SlurmPipelineExecutor(
                **common,
                workers=cfg.workers if step == "shards" else -1,
                time=slurm.time,
                partition=slurm.partition,
                cpus_per_task=slurm.cpus_per_task,
                mem_per_cpu_gb=slurm.mem_per_cpu_gb,
                qos=slurm.qos,
                job_name=f"{slurm.job_name}_{step}",
                env_command=slurm.env_command if slurm.env_command is not None else default_env_command(),
                sbatch_args=dict(slurm.sbatch_args),
            )
    return made


def _start_fresh(cfg: BuildConfig) -> None:
    """`--overwrite`: delete the dataset, its shards and the completion markers; otherwise refuse a root
    that this pipeline did not write (a rerun of the same command resumes without any flag)."""
    ours = logging_root(cfg).exists()
    if cfg.overwrite:  # the completion markers first: a kill midway leaves no task marked done
        for path in (logging_root(cfg), shards_root(cfg), cfg.root):
            discard(path)
    elif cfg.root.exists() and not ours and not cfg.resume:
        raise FileExistsError(f"{cfg.root} exists: pass --resume=true to continue or --overwrite=true")


def run_pipeline(cfg: BuildConfig) -> dict[str, Any]:
    """Run (local) or submit (slurm) the pipeline; the executors, for their job ids and logging dirs."""
    cfg = _absolute(cfg)
    _start_fresh(cfg)
    made = executors(cfg)
    last = made[list(made)[-1]]
    last.run()  # runs (or submits) the steps it depends on first
    return made
