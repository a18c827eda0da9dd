"""Result sections of `docs/benchmarks.md`, shared by the benchmark scripts and the sim study: a one-line
machine description and a section written between its markers (replaced on a rerun)."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import re
from pathlib import Path

_HEADER = (
    "# Benchmarks\n\nNumbers written by the scripts in `scripts/` and by `emma-sim-study --record`; each "
    "section says how it was measured.\n"
)


def machine(device: str = "cpu") -> str:
    """The CPU (or the CUDA GPU for a `cuda` device), core count and the versions that decide the numbers."""
    if device.startswith("cuda"):
        import torch

        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}"
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists() and (match := re.search(r"model name\s*:\s*(.+)", cpuinfo.read_text())):
        cpu = match.group(1)
    versions = ", ".join(
        f"{name} {importlib.metadata.version(name)}" for name in ("numpy", "hdbscan", "scikit-learn", "torch")
    )
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {versions}"


def publish(section: str, name: str, record: bool = True, doc: Path = Path("docs/benchmarks.md")) -> None:
    """Print a result section and, if `record`, put it in `doc` between `<!-- name:start -->` and
    `<!-- name:end -->` (replacing the previous one, else appending)."""
    print(section)
    if not record:
        return
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    text = doc.read_text() if doc.exists() else _HEADER
    block = f"{start}\n{section}\n{end}"
    if start in text:
        text = re.sub(f"{re.escape(start)}.*?{re.escape(end)}", lambda _: block, text, flags=re.S)
    else:
        text = f"{text.rstrip()}\n\n{block}\n"
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(text)
    print(f"\nrecorded in {doc}")
