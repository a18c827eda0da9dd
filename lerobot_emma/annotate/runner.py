"""`annotate_many`: stream requests through a backend with bounded concurrency, client-side rate limiting,
backoff on transient failures, validation retries, a cache and a progress bar, in input order."""

from __future__ import annotations

import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace

from tqdm.auto import tqdm

from lerobot_emma.annotate.backends import Backend, BackendError, TransientError, Turn, make_backend
from lerobot_emma.annotate.cache import AnnotationCache
from lerobot_emma.annotate.config import AnnotationRequest, AnnotationResult, AnnotatorConfig, check_request
from lerobot_emma.annotate.parse import InvalidAnswer
from lerobot_emma.annotate.prompt import Prompt, build_prompt
from lerobot_emma.annotate.questions import MOVE_REASONS, SEGMENTS, Question
from lerobot_emma.utils.progress import LineProgress, progress

logger = logging.getLogger(__name__)
DRY_RUN = "dry run"


@dataclass
class AnnotationStats:
    """Running counts, shown on the progress bar; pass one to `annotate_many` to read them afterwards."""

    ok: int = 0
    failed: int = 0
    cached: int = 0
    moves_failed: int = 0  # episodes kept without move reasons (`move_reasoning`)

    def add(self, result: AnnotationResult) -> None:
        if result.ok:
            self.ok += 1
            self.cached += result.cached
            self.moves_failed += result.move_error is not None
        else:
            self.failed += 1


class Unanswered(ValueError):
    """No valid answer after the last attempt; the message is the last validation outcome."""


class RateLimiter:
    """Spaces request starts at least 60 / per_minute seconds apart, across threads."""

    def __init__(self, per_minute: float | None, sleep: Callable[[float], None] = time.sleep) -> None:
        self._interval = 60.0 / per_minute if per_minute else 0.0
        self._next = 0.0
        self._lock = threading.Lock()
        self._sleep = sleep

    def wait(self) -> None:
        if not self._interval:
            return
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next)
            self._next = start + self._interval
        if start > now:
            self._sleep(start - now)


def annotate_many(
    requests: Iterable[AnnotationRequest], config: AnnotatorConfig, *, stats: AnnotationStats | None = None
) -> Iterator[AnnotationResult]:
    """Annotate each request; results come in input order, as they are ready.

    At most 2 x `concurrency` requests are pending at a time, so memory stays bounded on long streams. One
    bad episode never raises: its result carries `error`. Misconfiguration (no base_url, a named but unset
    key variable, a missing SDK) raises before the first request.
    """
    stats = stats if stats is not None else AnnotationStats()
    annotator = _Annotator(config)
    total = len(requests) if hasattr(requests, "__len__") else None
    bar = progress(total=total, desc="annotate", unit="episode", disable=not config.progress)
    pool = ThreadPoolExecutor(config.concurrency, thread_name_prefix="annotate")
    pending: deque[Future[AnnotationResult]] = deque()
    try:
        for request in requests:
            pending.append(pool.submit(annotator.annotate, request))
            while len(pending) >= 2 * config.concurrency or (pending and pending[0].done()):
                yield _report(pending.popleft().result(), stats, bar)
        while pending:
            yield _report(pending.popleft().result(), stats, bar)
    finally:  # also when the caller stops early: queued requests are dropped, running ones finish
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        annotator.close()


def _report(result: AnnotationResult, stats: AnnotationStats, bar: tqdm | LineProgress) -> AnnotationResult:
    stats.add(result)
    moves = {"moves_failed": stats.moves_failed} if stats.moves_failed else {}
    bar.set_postfix(ok=stats.ok, failed=stats.failed, cached=stats.cached, **moves, refresh=False)
    bar.update(1)
    if not result.ok and result.error != DRY_RUN:
        logger.warning("annotation failed for %s: %s", result.key, result.error)
    if result.move_error:
        logger.warning("no move reasons for %s: %s", result.key, result.move_error)
    return result


class _Annotator:
    """One configured backend, cache and rate limiter, shared by the worker threads."""

    def __init__(self, config: AnnotatorConfig) -> None:
        self._config = config
        needs_backend = config.backend != "heuristic" and not config.dry_run
        self._backend: Backend | None = make_backend(config) if needs_backend else None
        self._cache = AnnotationCache(config.cache_path) if config.cache_path and needs_backend else None
        self._limiter = RateLimiter(config.requests_per_minute)

    def annotate(self, request: AnnotationRequest) -> AnnotationResult:
        try:
            check_request(request)
            if self._config.dry_run:
                return self._dry_run(request)
            (subtasks, reasons), cached = self._answer(request, SEGMENTS, ())
        except Exception as error:  # one bad episode must not stop the stream
            return _failure(request, self._describe(error))
        result = AnnotationResult(request.key, subtasks, reasons, cached=cached)
        if not self._config.move_reasoning:
            return result
        try:
            (move_reasons,), _ = self._answer(request, MOVE_REASONS, subtasks)
            return replace(result, move_reasons=move_reasons)
        except Exception as error:
            return replace(result, move_error=self._describe(error))

    def _describe(self, error: Exception) -> str:
        known = isinstance(error, ValueError | BackendError)
        return self._redact(str(error) if known else f"{type(error).__name__}: {error}")

    def _dry_run(self, request: AnnotationRequest) -> AnnotationResult:
        prompt = build_prompt(request, self._config)
        tqdm.write(
            f"--- {request.key}: {prompt.segment_count} segments, {prompt.image_count} images\n{prompt.text}"
        )
        return _failure(request, DRY_RUN)

    def _answer(self, request: AnnotationRequest, question: Question, subtasks: tuple[str, ...]) -> tuple:
        """(validated labels, whether they came from the cache); `Unanswered` after the last attempt."""
        if self._backend is None:
            return question.heuristic(request, subtasks), False
        prompt = question.prompt(request, self._config, subtasks)
        cache_key = (request.key, prompt.digest(), self._config.backend, self._config.model_name)
        if self._cache and (labels := self._cache.get(cache_key)):
            return labels, True
        turns: list[Turn] = []
        outcome = "no response"
        for _ in range(self._config.max_attempts):
            answer = self._send(self._backend, prompt, turns)
            try:
                labels = question.parse(answer, prompt)
            except InvalidAnswer as error:
                outcome = error.outcome
                turns.append((answer, question.feedback(error, prompt)))
                continue
            if self._cache:
                self._cache.put(cache_key, labels)
            return labels, False
        raise Unanswered(outcome)

    def _send(self, backend: Backend, prompt: Prompt, turns: list[Turn]) -> str | None:
        """One answer, retrying transient failures with exponential backoff (or the server's Retry-After)."""
        config = self._config
        retry = 0
        while True:
            self._limiter.wait()
            try:
                return backend.complete(prompt, turns)
            except TransientError as error:
                if retry == config.max_retries:
                    raise
                delay = error.retry_after
                if delay is None:
                    delay = config.backoff_s * 2**retry * random.uniform(0.5, 1.0)
                time.sleep(min(delay, config.backoff_max_s))
                retry += 1

    def _redact(self, text: str) -> str:
        return self._backend.redact(text) if self._backend else text

    def close(self) -> None:
        if self._backend:
            self._backend.close()
        if self._cache:
            self._cache.close()


def _failure(request: AnnotationRequest, error: str) -> AnnotationResult:
    return AnnotationResult(request.key, None, None, error=error)
