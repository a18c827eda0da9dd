"""Progress of long stages: tqdm's bar on a terminal; off a terminal (CI, logs, pipes) a line now and then.

tqdm off a terminal writes a carriage-return update per refresh, which a log file keeps as hundreds of
updates glued together. `LineProgress` writes whole lines in tqdm's format instead: at the start, whenever
another `fraction` of the total is done or `seconds` have passed since the last line, and at the end.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import IO, Any

from tqdm.auto import tqdm

EVERY_FRACTION = 0.1
EVERY_SECONDS = 30.0


def progress(
    iterable: Iterable[Any] | None = None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    file: IO[str] | None = None,
) -> tqdm | LineProgress:
    """A progress bar over `iterable` (or updated by hand): tqdm on a terminal, `LineProgress` off one."""
    stream = file if file is not None else sys.stderr
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    if disable or _is_terminal(stream):
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, file=stream)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, file=stream)


def _is_terminal(stream: IO[str]) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class LineProgress:
    """The part of tqdm's interface the stages use (`update`, `set_postfix`, `close`, iteration, `with`),
    writing one line per report."""

    def __init__(
        self,
        iterable: Iterable[Any] | None = None,
        *,
        total: int | None = None,
        desc: str = "",
        unit: str = "it",
        file: IO[str] | None = None,
        fraction: float = EVERY_FRACTION,
        seconds: float = EVERY_SECONDS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.file = file if file is not None else sys.stderr
        self.fraction, self.seconds, self.clock = fraction, seconds, clock
        self.n, self.postfix = 0, ""
        self.start = self.clock()
        self._last_time, self._last_n, self._closed = self.start, 0, False
        self._write()

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("LineProgress was made without an iterable; call update() instead")
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self.clock()
        step = self.fraction * self.total if self.total else None
        if now - self._last_time >= self.seconds or (step and self.n - self._last_n >= step):
            self._write(now)

    def set_postfix(self, refresh: bool = False, **values: Any) -> None:
        """As tqdm's: `key=value` pairs shown after the counts (on the next line written)."""
        self.postfix = ", ".join(f"{key}={value}" for key, value in values.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self.n != self._last_n:
                self._write()

    def _write(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        line = tqdm.format_meter(
            self.n, self.total, now - self.start, ncols=0, prefix=self.desc, unit=self.unit,
            postfix=self.postfix or None,
        )  # fmt: skip
        self.file.write(line + "\n")
        self.file.flush()
        self._last_time, self._last_n = now, self.n
