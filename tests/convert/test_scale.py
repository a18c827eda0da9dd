"""`emma-build-dataset --executor=local|slurm` (datatrove) on the real sample: the merged dataset equals a
single-process build row for row; a kill -9 mid-task is finished by rerunning the same command; Slurm runs
through fake `sbatch` / `srun` / `scontrol` that record every submitted script and run its array tasks here.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from dataset_rows import assert_same_rows

from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.convert import BuildConfig, build
from lerobot_emma.convert.cli import main

pytest.importorskip("datatrove", reason="the scale extra is not installed: pip install -e '.[scale]'")

from lerobot_emma.convert.scale import shards_root, task_annotator

REPO = "local/bridge_emma"


@pytest.fixture(scope="module")
def single_process(bridge_rlds_sample: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("single") / "ds"
    assert build(BuildConfig(data_dir=bridge_rlds_sample, root=root, use_videos=False)).converted == 25
    return root


def _args(sample: Path, root: Path, *more: str) -> list[str]:
    return [f"--data_dir={sample}", f"--root={root}", "--use_videos=false", "--num_shards=4", *more]


def test_local_executor_4_tasks_2_workers_equals_a_single_process_build(
    bridge_rlds_sample: Path, tmp_path: Path, single_process: Path
):
    root = tmp_path / "ds"
    assert main(_args(bridge_rlds_sample, root, "--executor=local", "--workers=2")) == 0
    assert_same_rows(root, single_process, REPO)
    completions = root.with_name("ds.datatrove") / "shards-of-00004" / "completions"
    assert sorted(p.name for p in completions.iterdir()) == ["00000", "00001", "00002", "00003"]
    assert json.loads((root / "emma_build_report.json").read_text())["converted"] == 25


def _killed_mid_task(process: subprocess.Popen, root: Path) -> tuple[list[str], list[str]]:
    """SIGKILL the build once a task has finished and another has committed a part but not finished:
    (finished tasks, tasks killed mid-way)."""
    completions = root.with_name("ds.datatrove") / "shards-of-00004" / "completions"
    shards = shards_root(BuildConfig(root=root))
    deadline = time.monotonic() + 300
    while True:
        assert process.poll() is None, "the build ended before it could be killed"
        assert time.monotonic() < deadline, "no task finished within 5 minutes"
        done = sorted(p.name for p in completions.glob("*")) if completions.exists() else []
        midway = [
            f"{rank:05d}"
            for rank in range(4)
            if f"{rank:05d}" not in done
            and list((shards / f"shard-{rank:05d}-of-00004.parts").glob("part-*[0-9]"))
        ]
        if done and midway:
            break
        time.sleep(0.01)
    os.killpg(process.pid, signal.SIGKILL)  # the workers, mid-task, and the command waiting on them
    process.wait()
    return done, midway


@pytest.mark.long  # a whole sharded build killed and rerun: about a minute, so `make test-long`'s
def test_a_worker_killed_mid_task_is_finished_by_rerunning_the_same_command(
    bridge_rlds_sample: Path, tmp_path: Path, single_process: Path
):
    root = tmp_path / "ds"
    args = _args(bridge_rlds_sample, root, "--executor=local", "--workers=2", "--episodes_per_part=1")
    process = subprocess.Popen(
        [sys.executable, "-m", "lerobot_emma.convert.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        start_new_session=True,
    )
    done, midway = _killed_mid_task(process, root)
    assert not root.exists()  # killed before the merge
    shards = shards_root(BuildConfig(root=root))
    reports = {rank: shards / f"shard-{int(rank):05d}-of-00004" / "emma_build_report.json" for rank in done}
    finished_at = {rank: path.stat().st_mtime_ns for rank, path in reports.items()}

    assert main(args) == 0  # the same command again
    assert_same_rows(root, single_process, REPO)  # nothing lost, nothing duplicated
    for rank, path in reports.items():  # the finished tasks were not redone
        assert path.stat().st_mtime_ns == finished_at[rank]
    for rank in midway:  # the killed ones finished their own shard, each episode once
        report = json.loads(
            (shards / f"shard-{int(rank):05d}-of-00004" / "emma_build_report.json").read_text()
        )
        assert report["converted"] + report["skipped"] == len(range(int(rank), 25, 4))


def test_vlm_budgets_are_shared_among_the_tasks_running_at_once():
    share = task_annotator(AnnotatorConfig(concurrency=8, requests_per_minute=600), tasks=4)
    assert (share.concurrency, share.requests_per_minute) == (2, 150)
    assert task_annotator(AnnotatorConfig(concurrency=2), tasks=4).concurrency == 1  # one each at least
    assert task_annotator(AnnotatorConfig(), tasks=4).requests_per_minute is None


# ------------------------------------------------------------------------------------------ fake Slurm

SBATCH = """
import json, os, re, subprocess, sys
from pathlib import Path

record = Path(os.environ["FAKE_SLURM_DIR"])
options, script = sys.argv[1:-1], Path(sys.argv[-1]).read_text()
job_id = str(1000 + len(list(record.glob("job-*.json"))))
directives = {k: v for k, v in re.findall(r"^#SBATCH --([\\w-]+)=?(.*)$", script, re.M)}
option = lambda name: next((o.split("=", 1)[1] for o in options if o.startswith(f"--{name}=")), "")
export = dict(item.split("=", 1) for item in option("export").split(",")[1:])
jobs = {p.stem[4:]: json.loads(p.read_text()) for p in record.glob("job-*.json")}
ready = True
for condition in filter(None, option("dependency").split(",")):
    kind, *ids = condition.split(":")
    ready &= all(i in jobs and (kind == "afterany" or not any(jobs[i]["returncodes"])) for i in ids)
first, last = map(int, directives["array"].split("%")[0].split("-"))
codes = []
for task in range(first, last + 1) if ready else []:
    env = {**os.environ, **export, "SLURM_JOB_ID": job_id, "SLURM_ARRAY_JOB_ID": job_id,
           "SLURM_ARRAY_TASK_ID": str(task), "SLURM_NODELIST": "localhost", "SLURM_NODEID": "0"}
    log = directives["output"].replace("%A", job_id).replace("%a", str(task))
    with open(log, "w") as out:
        codes.append(subprocess.run(["bash", sys.argv[-1]], env=env, stdout=out, stderr=out).returncode)
(record / f"job-{job_id}.json").write_text(json.dumps({
    "options": options, "directives": directives, "script": script, "ran": ready, "returncodes": codes}))
print(f"Submitted batch job {job_id}")
"""
SRUN = """
import os, sys
args = sys.argv[1:]
while args[0].startswith("-"):
    args = args[2:] if args[0] == "-n" else args[1:]
os.execvp(args[0], args)
"""
SCONTROL = """
import sys
assert sys.argv[1:3] == ["show", "hostnames"], sys.argv
print("localhost")
"""


@pytest.fixture
def fake_slurm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """`sbatch`, `srun`, `scontrol` on PATH; every submitted job is recorded in the returned folder."""
    bin_dir, record = tmp_path / "fake_bin", tmp_path / "jobs"
    bin_dir.mkdir()
    record.mkdir()
    for name, body in {"sbatch": SBATCH, "srun": SRUN, "scontrol": SCONTROL}.items():
        path = bin_dir / name
        path.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
        path.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM_DIR", str(record))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return record


def _jobs(record: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(record.glob("job-*.json"))]


@pytest.mark.long  # every array task a fresh process, one after another: `make test-long`'s
def test_slurm_executor_submits_dependent_job_arrays(
    bridge_rlds_sample: Path, tmp_path: Path, single_process: Path, fake_slurm: Path, capsys
):
    root = tmp_path / "ds"
    args = _args(
        bridge_rlds_sample,
        root,
        "--executor=slurm",
        "--workers=2",
        "--slurm.partition=robots",
        "--slurm.cpus_per_task=3",
        "--slurm.time=01:30:00",
        '--slurm.sbatch_args={"account": "emma"}',
    )
    assert main(args) == 0
    assert_same_rows(root, single_process, REPO)  # every array task ran the real build, then the merge

    jobs = _jobs(fake_slurm)
    main_jobs = [job for job in jobs if "launch_pickled_pipeline" in job["script"]]
    shards, merge = main_jobs
    assert shards["directives"]["array"] == "0-3%2"  # 4 tasks, 2 at a time
    assert merge["directives"]["array"] == "0-0"
    for job in main_jobs:
        directives = job["directives"]
        assert (directives["partition"], directives["cpus-per-task"], directives["time"]) == (
            "robots",
            "3",
            "01:30:00",
        )
        assert directives["account"] == "emma"
        assert f"source {Path(sys.prefix) / 'bin' / 'activate'}" in job["script"]
        assert job["ran"] and job["returncodes"] and not any(job["returncodes"])
    shard_id = str(1000 + jobs.index(shards))
    assert f"--dependency=afterok:{shard_id}" in merge["options"]
    assert "Slurm job" in capsys.readouterr().out

    submitted = len(jobs)
    assert main(args) == 0  # everything finished: nothing is submitted again
    assert len(_jobs(fake_slurm)) == submitted


def test_executor_flags_are_checked():
    with pytest.raises(ValueError, match="partition"):
        BuildConfig(executor="slurm")
    with pytest.raises(ValueError, match="executor"):
        BuildConfig(executor="ray")
    with pytest.raises(ValueError, match="shard_index"):
        BuildConfig(executor="local", num_shards=2, shard_index=1)
    with pytest.raises(ValueError, match="workers"):
        BuildConfig(executor="local", workers=0)
