"""What the annotation stage is asked (`AnnotationRequest`), how (`AnnotatorConfig`) and what it answers
(`AnnotationResult`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

BACKENDS = ("heuristic", "openai", "gemini")
DEFAULT_MODELS = {"openai": "Qwen/Qwen2.5-VL-7B-Instruct", "gemini": "gemini-1.5-pro"}
DEFAULT_KEY_ENVS = {"openai": "OPENAI_API_KEY", "gemini": "GEMINI_API_KEY"}


@dataclass
class AnnotatorConfig:
    """How subtasks and reasons are produced. Generation defaults are the paper's Gemini settings."""

    # `heuristic` (offline, from gripper events and motion), `openai` (any OpenAI-compatible chat-completions
    # server: vLLM, `transformers serve`, Ollama, OpenAI) or `gemini` (google-genai SDK, optional extra).
    backend: str = "heuristic"
    # Model name sent to the server; None = the backend's default (see `DEFAULT_MODELS`).
    model: str | None = None
    # openai: server root ending in /v1, e.g. http://127.0.0.1:8000/v1 (required); gemini: optional override.
    base_url: str | None = None
    # Environment variable holding the API key (default OPENAI_API_KEY / GEMINI_API_KEY). The key itself is
    # never a config value, so it is never written to disk, the cache or logs. openai: optional.
    api_key_env: str | None = None
    # Also ask ECoT's move-reasoning question (`annotate.move_reasons`), one more request per episode: a
    # reason per frame for `observation.ecot.move_reason` (the heuristic backend writes a template). When it
    # fails, the episode keeps its subtasks and reasons, its move reasons stay "" and the report says why.
    move_reasoning: bool = False
    # Frames per segment sent to the VLM, evenly spread from the segment's first to its last frame.
    frames_per_segment: int = 3
    # Frames are resized so their longest side has this many pixels, then encoded as JPEG.
    image_size: int = 224
    # Answers are validated; an invalid one is retried with the validation error fed back, this many
    # attempts in all (the paper: 3), then the episode fails.
    max_attempts: int = 3
    # Requests in flight at once (threads).
    concurrency: int = 4
    # Client-side limit on HTTP requests per minute, retries included; None = unlimited.
    requests_per_minute: float | None = None
    # Per-request timeout in seconds (openai: httpx connect/read/write timeouts; gemini: the SDK's timeout).
    timeout_s: float = 60.0
    # Retries of one request after a transient failure (HTTP 408/429/5xx, timeout, connection error).
    max_retries: int = 5
    # Exponential backoff: first delay in seconds, doubled per retry (with jitter), capped at backoff_max_s.
    # A server's `Retry-After` (seconds) replaces the computed delay, under the same cap.
    backoff_s: float = 1.0
    backoff_max_s: float = 60.0
    # SQLite file caching validated VLM answers per (episode, prompt + images, backend, model), so a rerun
    # asks only for what is missing; None = no cache. The heuristic backend is not cached (it is cheap).
    cache_path: Path | None = None
    # Print each episode's prompt and image count, call nothing, return failed results ("dry run").
    dry_run: bool = False
    # Sampling settings (paper: temperature 1.5, top_p 0.99, top_k 0, 4096 output tokens). top_k 0 means no
    # top-k truncation and is then not sent (OpenAI's API has no top_k; vLLM and Gemini accept it).
    temperature: float = 1.5
    top_p: float = 0.99
    top_k: int = 0
    max_output_tokens: int = 4096
    # Show a tqdm progress bar with ok / failed / cached counts.
    progress: bool = True

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in ("frames_per_segment", "image_size", "max_attempts", "concurrency", "max_output_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("timeout_s", "backoff_max_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.max_retries < 0 or self.backoff_s < 0 or self.top_k < 0:
            raise ValueError("max_retries, backoff_s and top_k must be >= 0")
        if self.requests_per_minute is not None and self.requests_per_minute <= 0:
            raise ValueError(f"requests_per_minute must be > 0, got {self.requests_per_minute}")
        if self.cache_path is not None:
            self.cache_path = Path(self.cache_path)

    @property
    def model_name(self) -> str:
        """The model actually used (the backend's default when `model` is None)."""
        return self.model or DEFAULT_MODELS.get(self.backend, self.backend)

    @property
    def key_env(self) -> str | None:
        return self.api_key_env or DEFAULT_KEY_ENVS.get(self.backend)


@dataclass(frozen=True)
class AnnotationRequest:
    """One episode to annotate."""

    key: str  # episode key (`Episode.key`)
    instruction: str
    segment_ids: np.ndarray  # (T,) 0..n-1, non-decreasing
    frames: np.ndarray  # (T, H, W, 3) uint8, the primary camera
    states: np.ndarray  # (T, 7) end-effector [xyz, rpy, gripper]
    actions: np.ndarray  # (T, 7), gripper action 1 = open

    @property
    def num_segments(self) -> int:
        return int(self.segment_ids[-1]) + 1


@dataclass(frozen=True)
class AnnotationResult:
    """One (subtask, reason) per segment, or why there is none; with `move_reasoning`, one move reason per
    frame, or why there is none."""

    key: str
    subtasks: tuple[str, ...] | None  # one per segment, None on failure
    reasons: tuple[str, ...] | None
    error: str | None = None  # why it failed: the last validation outcome, or the transport error
    cached: bool = False
    move_reasons: tuple[str, ...] | None = None  # one per frame; None when not asked or failed
    move_error: str | None = None  # why the move reasons failed (the episode itself is fine)

    @property
    def ok(self) -> bool:
        return self.error is None


def check_request(request: AnnotationRequest) -> None:
    """Raise `ValueError` naming what is wrong; the runner turns it into a failed result."""
    ids = np.asarray(request.segment_ids)
    length = len(ids)
    if ids.ndim != 1 or length == 0:
        raise ValueError(f"invalid request: segment_ids must be a non-empty (T,) array, got {ids.shape}")
    if ids[0] != 0 or np.any(np.diff(ids) < 0) or np.any(np.diff(ids) > 1):
        raise ValueError("invalid request: segment_ids must run 0..n-1 without gaps, non-decreasing")
    frames = np.asarray(request.frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != length or frames.shape[3] != 3:
        raise ValueError(f"invalid request: frames must be ({length}, H, W, 3) uint8, got {frames.shape}")
    for name in ("states", "actions"):
        array = np.asarray(getattr(request, name))
        if array.shape != (length, 7) or not np.all(np.isfinite(array)):
            raise ValueError(f"invalid request: {name} must be finite ({length}, 7), got {array.shape}")
