"""The benchmark scripts' `publish`: sections go to this repository's docs/benchmarks.md wherever the
scripts are run from (`lerobot_emma.utils.report` writes them)."""

from __future__ import annotations

from functools import partial
from pathlib import Path

from lerobot_emma.utils.report import machine, publish

DOC = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
publish = partial(publish, doc=DOC)

__all__ = ["DOC", "machine", "publish"]
