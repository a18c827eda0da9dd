"""System libraries the Python packages load at run time, installed with apt (non-interactive, idempotent).

    python -m lerobot_emma.setup.system_packages torchcodec     # `make install` runs it

`torchcodec` (LeRobot's default video decoder) ships one build per FFmpeg major version and loads
whichever finds FFmpeg's shared libraries; a fresh Debian has none, so LeRobot prints torchcodec's
traceback on import and falls back to pyav. This picks the newest FFmpeg major that both the installed
torchcodec links against (its `libtorchcodec_core<N>.so`) and the machine's own apt sources serve
(bookworm: FFmpeg 5.1), installs those library packages, and checks that torchcodec loads. Without root
or sudo it says what to run and leaves LeRobot on pyav.

`emma-sim-setup` (`lerobot_emma.setup.simulators`) uses the same apt helpers for the simulators' packages.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

FFMPEG_LIBRARY = re.compile(r"^\s*((?:libav|libsw|libpostproc)[a-z]*)\.so\.(\d+)\b")


class SetupError(RuntimeError):
    """A step that cannot be completed; the message says what to do."""


def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if result.returncode != 0:
        raise SetupError(f"`{' '.join(cmd)}` failed ({result.returncode}):\n{result.stderr.strip()[-2000:]}")
    return result


def as_root(cmd: list[str]) -> list[str]:
    """`cmd` as root: directly, else through non-interactive sudo, else a clear error."""
    if os.geteuid() == 0:
        return cmd
    if shutil.which("sudo") and subprocess.run(["sudo", "-n", "true"], capture_output=True).returncode == 0:
        return ["sudo", "-n", *cmd]
    raise SetupError(f"root is needed to run: {' '.join(cmd)}")


def missing_packages(packages: list[str]) -> list[str]:
    def installed(name: str) -> bool:
        query = subprocess.run(["dpkg-query", "-W", "-f=${Status}", name], capture_output=True, text=True)
        return query.returncode == 0 and query.stdout.endswith("installed")

    return [p for p in packages if not installed(p)]


def apt_install(packages: list[str], *, update: bool = True) -> None:
    """`apt-get install` without prompts or recommends (after `apt-get update` unless told not to)."""
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    if update:
        run(as_root(["apt-get", "update", "-qq"]), env=env)
    run(as_root(["apt-get", "install", "-y", "-qq", "--no-install-recommends", *packages]), env=env)


def apt_candidate(package: str) -> bool:
    """Whether the machine's apt sources offer `package`."""
    policy = subprocess.run(["apt-cache", "policy", package], capture_output=True, text=True)
    match = re.search(r"Candidate:\s*(\S+)", policy.stdout)
    return bool(match) and match.group(1) != "(none)"


# ---------------------------------------------------------------------------------------- torchcodec


def torchcodec_dir() -> Path | None:
    spec = importlib.util.find_spec("torchcodec")
    locations = spec.submodule_search_locations if spec else None
    return Path(next(iter(locations))) if locations else None


def ffmpeg_packages(ldd_output: str) -> list[str]:
    """The Debian packages of the FFmpeg libraries in `ldd`'s output (`libavcodec.so.59` ->
    `libavcodec59`: Debian names each FFmpeg library package after its soname)."""
    lines = ldd_output.splitlines()
    return sorted({m.group(1) + m.group(2) for line in lines if (m := FFMPEG_LIBRARY.match(line))})


def ffmpeg_choices(folder: Path) -> dict[int, list[str]]:
    """FFmpeg major -> the packages its torchcodec build needs, newest major first."""
    builds = {}
    for library in folder.glob("libtorchcodec_core*.so"):
        major = library.stem.removeprefix("libtorchcodec_core")
        if major.isdigit():
            builds[int(major)] = ffmpeg_packages(run(["ldd", str(library)]).stdout)
    return dict(sorted(builds.items(), reverse=True))


def torchcodec_loads() -> bool:
    probe = "from torchcodec.decoders import VideoDecoder"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def pick_ffmpeg(choices: dict[int, list[str]]) -> tuple[int, list[str]] | None:
    """The newest FFmpeg major whose library packages the apt sources offer."""
    for major, packages in choices.items():
        if packages and all(apt_candidate(p) for p in packages):
            return major, packages
    return None


def ensure_torchcodec() -> str:
    """Install the FFmpeg libraries torchcodec needs; returns what was done, in one line."""
    folder = torchcodec_dir()
    if folder is None:
        return "torchcodec is not installed: nothing to do"
    if torchcodec_loads():
        return "torchcodec loads FFmpeg: present"
    choices = ffmpeg_choices(folder)
    if not choices:
        raise SetupError(f"no libtorchcodec_core<N>.so in {folder}: cannot tell which FFmpeg it needs")
    choice = pick_ffmpeg(choices)
    updated = choice is None  # empty or stale package lists: refresh them once
    if updated:
        run(as_root(["apt-get", "update", "-qq"]), env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
        choice = pick_ffmpeg(choices)
    if choice is None:
        offered = ", ".join(f"FFmpeg {major}" for major in choices)
        raise SetupError(f"the apt sources offer none of the FFmpeg versions torchcodec needs ({offered})")
    major, packages = choice
    apt_install(missing_packages(packages), update=not updated)
    if not torchcodec_loads():
        raise SetupError(f"installed FFmpeg {major} ({' '.join(packages)}), yet torchcodec fails to load")
    return f"torchcodec: installed the FFmpeg {major} libraries ({' '.join(packages)})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=["torchcodec"], help="the Python package whose libraries to install")
    parser.parse_args()
    try:
        print(f"[install] {ensure_torchcodec()}", flush=True)
    except SetupError as error:  # LeRobot still decodes with pyav: say so, do not fail the install
        print(f"[install] {error}; LeRobot falls back to the pyav video decoder", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
