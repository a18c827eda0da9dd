"""Per-episode work of the builder: load, label, annotate, assemble frames; a failure is a `SkipEpisode`.

Stages run as a stream so annotation (possibly a remote VLM) can keep several requests in flight while
episodes keep flowing in order.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from lerobot_emma.annotate import AnnotationRequest, AnnotatorConfig, annotate_many
from lerobot_emma.annotate.release import ReleasedEpisode, ReleaseLookup, ReleaseMismatch
from lerobot_emma.bridge import CorruptRecordError
from lerobot_emma.convert.frames import SegmentText, camera_frames, episode_frames, relabel_actions
from lerobot_emma.episode import Episode, EpisodeCandidate
from lerobot_emma.gripper import GripperLocatorConfig, load_detector, locate_gripper
from lerobot_emma.gripper.locate import no_detector_note
from lerobot_emma.labels import LabelConfig, TrajectoryLabels, label_trajectory
from lerobot_emma.objects import ObjectDetectorConfig, detect_objects, load_object_detector, object_phrases


class SkipEpisode(ValueError):
    """An episode that cannot be converted; `category` groups the report's summary, `key` is the
    episode's (`Episode.key`) once it was read."""

    def __init__(self, category: str, detail: str, key: str | None = None):
        super().__init__(f"{category}: {detail}")
        self.category, self.key = category, key


@dataclass(frozen=True)
class EpisodeSettings:
    """What the per-episode stages need from the build configuration."""

    cameras: tuple[str, ...]
    image_size: int | None
    action_mode: str
    skip_no_instruction: bool
    labels: LabelConfig
    # Released annotations to match each episode against (`annotate.release`), and whether an episode
    # they lack is skipped (else labelled and annotated here).
    release: ReleaseLookup | None = None
    skip_unreleased: bool = False


@dataclass
class PreparedEpisode:
    """A loaded, labelled episode waiting for its annotation."""

    candidate: EpisodeCandidate
    episode: Episode
    labels: TrajectoryLabels
    images: dict[str, np.ndarray]
    gripper_px: np.ndarray | None = None  # (T, 2) image fractions, NaN = unknown; None = not localised
    gripper_note: str = ""
    annotation_note: str = ""  # what the annotator could not answer (the episode is still written)
    objects_note: str = ""  # why VISIBLE OBJECTS were not detected
    release: ReleasedEpisode | None = None  # what released annotations fix (None: not in a release)

    def request(self) -> AnnotationRequest:
        return AnnotationRequest(
            key=self.episode.key,
            instruction=self.episode.instruction,
            segment_ids=self.labels.segment_ids,
            frames=next(iter(self.images.values())),  # the first requested camera
            states=self.episode.states,
            actions=self.episode.actions,
        )


@dataclass
class SkippedEpisode:
    candidate: EpisodeCandidate
    error: SkipEpisode


def load_episode(candidate: EpisodeCandidate, settings: EpisodeSettings) -> Episode:
    try:
        episode = candidate.load(True)
    except SkipEpisode:  # the source's own verdict, e.g. an unsuccessful simulator rollout
        raise
    except CorruptRecordError as error:
        raise SkipEpisode("corrupt record", str(error)) from error
    except (ValueError, OSError) as error:  # length mismatch, unsafe pickle, missing file, bad JPEG, ...
        raise SkipEpisode("malformed episode", str(error)) from error
    if settings.skip_no_instruction and not episode.instruction.strip():
        raise SkipEpisode("no language instruction", episode.key, episode.key)
    if settings.action_mode == "relabelled":
        try:
            episode = relabel_actions(episode)
        except ValueError as error:
            raise SkipEpisode("invalid trajectory", f"{episode.key}: {error}", episode.key) from error
    return episode


def _released(episode: Episode, settings: EpisodeSettings) -> ReleasedEpisode | None:
    """The episode as the configured releases annotate it (None: no release, or not in it)."""
    if settings.release is None:
        return None
    try:
        released = settings.release.match(episode)
    except ReleaseMismatch as error:
        raise SkipEpisode("release mismatch", str(error), episode.key) from error
    if released is None and settings.skip_unreleased:
        raise SkipEpisode("not in the release", episode.key, episode.key)
    return released


def prepare(candidate: EpisodeCandidate, settings: EpisodeSettings) -> PreparedEpisode:
    episode = load_episode(candidate, settings)
    released = _released(episode, settings)
    if released is not None:
        episode = released.episode
    try:
        images = camera_frames(episode, settings.cameras, settings.image_size)
    except ValueError as error:
        raise SkipEpisode("missing images", f"{episode.key}: {error}") from error
    if settings.labels.segmentation.source == "phases" and episode.phases is None:
        raise SkipEpisode("no phases", f"{episode.key}: segments=phases needs a recording with phases")
    if released is not None and released.labels is not None:
        return PreparedEpisode(candidate, episode, released.labels, images, release=released)
    try:
        labels = label_trajectory(
            episode.states, episode.actions, config=settings.labels, phases=episode.phases
        )
    except ValueError as error:  # NaN/inf, wrong shapes, length mismatch
        raise SkipEpisode("invalid trajectory", f"{episode.key}: {error}", episode.key) from error
    return PreparedEpisode(candidate, episode, labels, images, release=released)


def prepared_stream(
    candidates: Iterator[EpisodeCandidate], settings: EpisodeSettings
) -> Iterator[PreparedEpisode | SkippedEpisode]:
    for candidate in candidates:
        try:
            yield prepare(candidate, settings)
        except SkipEpisode as error:
            yield SkippedEpisode(candidate, error)


KNOWN_TRACK = "known track from the source (not localised)"
RELEASE_TRACK = "the release's pixels (not localised)"


def _load[C, D](load: Callable[[C], D], config: C, consequence: str) -> tuple[D | None, str]:
    """A detector from its config; without weights, None and why its output stays unknown."""
    try:
        return load(config), ""
    except (OSError, ValueError) as error:  # offline without a local copy, or a bad model id
        return None, no_detector_note(error, consequence)


def gripper_stream(
    items: Iterator[PreparedEpisode | SkippedEpisode], config: GripperLocatorConfig, camera: str
) -> Iterator[PreparedEpisode | SkippedEpisode]:
    """Fill each episode's gripper track. An episode whose source knows it (`Episode.gripper_px`, e.g. a
    simulator's projection) keeps that track whatever the method; the others are localised as configured.
    Episodes stream through the builder one at a time, so a projection is fitted per episode here
    (`locate_grippers` fits whole scenes offline); the detector is loaded once, when first needed."""
    per_episode = replace(config, fit_scope="episode")
    detector = functools.cache(lambda: _load(load_detector, config, "pixels left NaN"))
    for item in items:
        if isinstance(item, PreparedEpisode):
            if item.release is not None and item.release.gripper_px is not None:
                item.gripper_px, item.gripper_note = item.release.gripper_px, RELEASE_TRACK
            elif item.episode.gripper_px is not None:
                item.gripper_px, item.gripper_note = item.episode.gripper_px, KNOWN_TRACK
            elif config.method != "none":
                model, failure = detector()
                if model is None:
                    item.gripper_note = failure
                else:
                    episode = replace(item.episode, images={camera: item.images[camera]})
                    track = locate_gripper(episode, camera, per_episode, model)
                    item.gripper_px, item.gripper_note = track.pixels, track.note
        yield item


def objects_stream(
    items: Iterator[PreparedEpisode | SkippedEpisode], config: ObjectDetectorConfig, camera: str
) -> Iterator[PreparedEpisode | SkippedEpisode]:
    """Fill the object boxes of episodes whose source has none (`objects.detect_objects` on `camera`); the
    detector is loaded once, when first needed. Without weights the boxes stay unknown, with the reason."""
    detector = functools.cache(lambda: _load(load_object_detector, config, "boxes left unknown"))
    for item in items:
        if (
            isinstance(item, PreparedEpisode)
            and item.episode.object_boxes is None
            and config.method != "none"
        ):
            model, failure = detector()
            if model is None:
                item.objects_note = failure
            else:
                phrases = object_phrases(item.episode.instruction)
                boxes = detect_objects(item.images[camera], phrases, model, config.score_threshold)
                item.episode = replace(item.episode, object_boxes=boxes)
        yield item


def annotated_stream(
    items: Iterator[PreparedEpisode | SkippedEpisode], annotator: AnnotatorConfig | None
) -> Iterator[tuple[PreparedEpisode, list[dict]] | SkippedEpisode]:
    """Frames of each episode in input order, with subtasks and reasons when an annotator is given (or a
    release gives them); an episode whose annotation fails is skipped, never written with wrong labels."""
    if annotator is None:
        for item in items:
            yield _unannotated(item)
        return
    waiting: deque[PreparedEpisode | SkippedEpisode] = deque()

    def requests() -> Iterator[AnnotationRequest]:
        for item in items:
            waiting.append(item)
            if _needs_annotation(item):
                yield item.request()

    for result in annotate_many(requests(), annotator):
        while not _needs_annotation(waiting[0]):
            yield _unannotated(waiting.popleft())
        item = waiting.popleft()
        if result.ok:
            if result.move_error:
                item.annotation_note = f"move reasons: {result.move_error}"
            text = SegmentText(result.subtasks, result.reasons, result.move_reasons or ())
            yield item, _frames(item, text)
        else:
            yield SkippedEpisode(
                item.candidate, SkipEpisode("annotation failed", f"{item.episode.key}: {result.error}")
            )
    for item in waiting:  # those after the last annotated one
        yield _unannotated(item)


def _needs_annotation(item: PreparedEpisode | SkippedEpisode) -> bool:
    return isinstance(item, PreparedEpisode) and not (item.release and item.release.annotated)


def _unannotated(
    item: PreparedEpisode | SkippedEpisode,
) -> tuple[PreparedEpisode, list[dict]] | SkippedEpisode:
    """A skipped episode as it is; a prepared one with the release's subtasks and reasons, or none."""
    if isinstance(item, SkippedEpisode):
        return item
    released = item.release if item.release and item.release.annotated else None
    text = SegmentText(released.subtasks, released.reasons) if released else SegmentText()
    return item, _frames(item, text)


def _frames(item: PreparedEpisode, text: SegmentText) -> list[dict]:
    frames = episode_frames(item.episode, item.labels, item.images, text, item.gripper_px)
    return frames if item.release is None else item.release.apply(frames)
