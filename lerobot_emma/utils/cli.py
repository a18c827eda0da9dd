"""Shared command-line plumbing: draccus dataclass configs (like LeRobot's scripts) and quiet output."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Sequence

import draccus


def _underscored(arg: str) -> str:
    """`--num-shards=4` -> `--num_shards=4`: accept the hyphenated spelling people type for flags."""
    if not arg.startswith("--"):
        return arg
    name, sep, value = arg.partition("=")
    return "--" + name[2:].replace("-", "_") + sep + value


def parse_config[T](config_class: type[T], args: Sequence[str] | None, prog: str) -> T:
    """Parse `args` (default: the command line) into `config_class`; `--config_path=<yaml>` loads a file."""
    args = sys.argv[1:] if args is None else args
    try:
        return draccus.parse(config_class, args=[_underscored(a) for a in args], prog=prog)
    except draccus.utils.ParsingError as error:
        cause = _innermost(error)
        if isinstance(cause, ValueError):  # a config's own check: its message, not draccus's traceback
            raise SystemExit(f"{prog}: {cause}") from None
        raise


def _innermost(error: BaseException) -> BaseException:
    """The error under draccus's nested `ParsingError`s (one per config level)."""
    while isinstance(error, draccus.utils.ParsingError) and error.__cause__ is not None:
        error = error.__cause__
    return error


def setup_console() -> None:
    """Warnings and errors only, from us and from the libraries that otherwise print per episode while
    our progress bar runs: HF datasets' `Map` bars, FFmpeg's info lines (LeRobot hands FFmpeg's logging
    back to its default callback after each video, at FFmpeg's level) and the SVT-AV1 encoder's banner
    (its `SVT_LOG` level; 1 = errors)."""
    import av
    import datasets

    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("SVT_LOG", "1")
    datasets.disable_progress_bars()
    av.logging.set_libav_level(av.logging.WARNING)
