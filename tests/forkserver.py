"""`python -m <module> <args>` without paying the imports each time: a server process imports torch, LeRobot
and this package once, then forks a child per command. The child is a process of its own (its own globals,
logging, RNG, working folder and environment, its output in a file, its exit code returned), run with
`runpy` exactly as `python -m` runs the module; only the imports it starts with are already done. A fresh
interpreter costs about 11 s of imports here, more than most of the commands the tests run.
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import subprocess
import sys
from pathlib import Path

# The libraries behind `lerobot-train` / `lerobot-eval` and the policy, not the scripts themselves: runpy
# must be the one to execute a script module, as `python -m` does.
PRELOAD = (
    "torch",
    "lerobot.configs.train",
    "lerobot.configs.eval",
    "lerobot.datasets.factory",
    "lerobot.envs.factory",
    "lerobot.policies.factory",
    "lerobot_emma.policy.modeling_emma",
)
SERVER = r"""
import atexit, importlib, json, os, runpy, sys, traceback
for name in sys.argv[1:]:
    importlib.import_module(name)
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            log = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0); os.dup2(log, 1); os.dup2(log, 2)
            os.chdir(job["cwd"])
            os.environ.clear(); os.environ.update(job["env"])
            sys.argv = [job["module"], *job["args"]]
            runpy.run_module(job["module"], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
            if isinstance(stop.code, str):
                print(stop.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
        finally:
            atexit._run_exitfuncs()
            sys.stdout.flush(); sys.stderr.flush()
            os._exit(code)
    print(json.dumps({"pid": pid}), flush=True)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"rc": os.waitstatus_to_exitcode(status)}), flush=True)
"""


class ForkServer:
    """One server per test process, started on first use, stopped at exit."""

    def __init__(self, env: dict[str, str]) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-c", SERVER, *PRELOAD],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        atexit.register(self.process.kill)
        assert self._reply(timeout=300) == {"ready": True}, "the fork server did not start"

    def _reply(self, timeout: float) -> dict:
        ready, _, _ = select.select([self.process.stdout], [], [], timeout)
        line = self.process.stdout.readline() if ready else ""
        if not line:
            raise TimeoutError(f"no answer from the fork server within {timeout:.0f} s")
        return json.loads(line)

    def run(
        self, module: str, args: list[str], cwd: Path, env: dict[str, str], log: Path, timeout: float
    ) -> int:
        """`python -m module *args` in `cwd` with `env`, output to `log`; its exit code."""
        job = {"module": module, "args": args, "cwd": str(cwd), "env": env, "log": str(log)}
        self.process.stdin.write(json.dumps(job) + "\n")
        self.process.stdin.flush()
        pid = self._reply(timeout=60)["pid"]
        try:
            return self._reply(timeout=timeout)["rc"]
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)
            raise


_server: ForkServer | None = None


def fork_server(env: dict[str, str]) -> ForkServer:
    """This process's server, started with `env` (what imports read, e.g. HF_HUB_OFFLINE, is fixed then)."""
    global _server
    if _server is None or _server.process.poll() is not None:
        _server = ForkServer(env)
    return _server
