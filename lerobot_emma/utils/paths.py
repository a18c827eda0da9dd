"""Where the project finds the read-only `shared/` folder (reference notes and sample data)."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the checkout (lerobot_emma/utils/paths.py)


def shared_dir() -> Path:
    """`$EMMA_SHARED`, else `<project root>/../shared` (it sits next to the checkout)."""
    return Path(os.environ.get("EMMA_SHARED") or PROJECT_ROOT.parent / "shared")


def bridge_rlds_sample_dir() -> Path:
    """The real BridgeV2 RLDS sample (`bridge_dataset` 1.0.0, 25 episodes x 10 steps)."""
    return shared_dir() / "data" / "bridge_rlds_sample" / "1.0.0"
