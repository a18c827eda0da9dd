"""Episodes -> LeRobotDataset v3 with the Emma columns: parts, shards, resume, skip report, card, push."""

from lerobot_emma.convert.builder import BuildSummary, build, merge
from lerobot_emma.convert.config import BuildConfig
from lerobot_emma.convert.report import read_report

__all__ = ["BuildConfig", "BuildSummary", "build", "merge", "read_report"]
