"""Gripper pixel track of an episode: none, raw detections, ECoT's track, or detections fitted to our
projection of the state.

This fills `observation.emma.gripper_px`: (x, y) fractions of image width/height, NaN where unknown. A
dataset build must never stop here, so missing weights or frames give NaN tracks whose `note` says why.

Which one a dataset should use: Emma-X's released CURRENT GRIPPER pixels and ECoT's GRIPPER POSITION are
ECoT's track (`ecot_track.py`) over ECoT's mask pixel (`pixel_rule.py`), so `method="ecot"` with
`pixel_rule="ecot"` (the defaults) gives the pixels those formats were trained on. `projection` is ours: a
full projective camera, optionally shared by a scene's episodes, and closer to the truth under Bridge's
close-up perspective (`scripts/bench_gripper_track.py` measures both).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lerobot_emma.episode import Episode
from lerobot_emma.gripper.ecot_track import ecot_track
from lerobot_emma.gripper.pixel_rule import PIXEL_RULES
from lerobot_emma.gripper.projection import KINDS, ProjectionFit, RansacConfig, fit_scene_projection

if TYPE_CHECKING:
    from lerobot_emma.gripper.detector import GripperDetector

METHODS = ("none", "ecot", "projection", "detector")
FIT_SCOPES = ("episode", "scene")


@dataclass
class GripperLocatorConfig:
    """How `locate_gripper` finds the gripper."""

    # "none": all NaN; "detector": raw per-frame detections; "ecot": ECoT's track (missed frames filled
    # from the nearest detected one, an affine RANSAC fit per episode, every frame predicted, truncated to
    # ints: what Emma-X's and ECoT's released pixels are); "projection": our fit of a state->pixel camera
    # (`projection`, `fit_scope`, `ransac_*` below), which gives every frame a position too.
    method: str = "ecot"
    query: str = "the black robotic gripper"  # OWLv2 text query (ECoT's)
    owl_model: str = "google/owlv2-base-patch16-ensemble"  # Hub id or local folder
    sam_model: str = "facebook/sam-vit-base"  # Hub id or local folder
    use_sam: bool = True  # False: the pixel is the box centre, whatever `pixel_rule`
    # How a SAM mask becomes one pixel: "ecot" (ECoT's `mask_to_pos_naive`: the bottom-right-most mask
    # pixel moved up-left by width/16 and height/24, as Emma-X's and ECoT's pixels were made) or
    # "centroid" (the mask's centre of mass; the box centre for an empty mask). `pixel_rule.py`.
    pixel_rule: str = "ecot"
    score_threshold: float = 0.1  # OWLv2 sigmoid score under which a frame counts as not detected
    batch_size: int = 8  # frames per detector forward pass
    device: str = "cpu"  # torch device of the detector, e.g. "cuda"
    # "dlt": full projective camera (exact under perspective, needs >= 6 inliers); "affine": ECoT's map,
    # exact only for a distant (weak-perspective) camera.
    projection: str = "dlt"
    ransac_iterations: int = 1000  # most RANSAC samples (it stops earlier once confident)
    ransac_threshold_px: float = 4.0  # inlier reprojection error, in pixels of the episode's frames
    ransac_min_inliers: int = 8  # fewer inliers: the fit fails and the track stays NaN
    ransac_seed: int = 0  # fixed so builds are reproducible
    # "episode": one fit per episode; "scene": one fit over the episodes sharing `Episode.source` (one
    # camera set-up in Bridge), far more points, so it survives episodes the detector mostly missed.
    fit_scope: str = "scene"
    # (height, width) used to turn fractions into pixels when `detections` are given for an episode that
    # carries no frames of the camera (Bridge frames are 256 x 256).
    image_hw: tuple[int, int] = (256, 256)

    def __post_init__(self) -> None:
        for name, value, choices in (
            ("method", self.method, METHODS),
            ("pixel_rule", self.pixel_rule, PIXEL_RULES),
            ("projection", self.projection, KINDS),
            ("fit_scope", self.fit_scope, FIT_SCOPES),
        ):
            if value not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {value!r}")

    def ransac(self) -> RansacConfig:
        return RansacConfig(
            iterations=self.ransac_iterations,
            threshold_px=self.ransac_threshold_px,
            min_inliers=self.ransac_min_inliers,
            seed=self.ransac_seed,
        )


@dataclass
class GripperTrack:
    """The gripper's pixel track of one episode."""

    pixels: np.ndarray  # (T, 2) float32 (x, y) fractions of width/height, NaN = unknown
    detected: np.ndarray  # (T,) bool: the detector found the gripper in this frame
    fit: ProjectionFit | None  # the projection (shared by a scene's episodes; maybe failed), None if none ran
    note: str  # what happened, for logs and the build report


def _nan_track(length: int, note: str) -> GripperTrack:
    return GripperTrack(np.full((length, 2), np.nan, np.float32), np.zeros(length, dtype=bool), None, note)


def load_detector(config: GripperLocatorConfig) -> GripperDetector:
    """The OWLv2 (+ SAM) detector the config names; raises OSError when its weights are not available."""
    from lerobot_emma.gripper.detector import OwlSamDetector

    return OwlSamDetector.from_pretrained(
        config.owl_model,
        config.sam_model if config.use_sam else None,
        query=config.query,
        score_threshold=config.score_threshold,
        batch_size=config.batch_size,
        device=config.device,
        pixel_rule=config.pixel_rule,
    )


def no_detector_note(error: Exception, consequence: str = "pixels left NaN") -> str:
    """Why a detector's output stays unknown: the loader's error, its first line only (transformers adds a
    paragraph of advice on offline mode)."""
    first_line = next(iter(str(error).strip().splitlines()), "")
    return f"no detector weights available: {consequence} ({type(error).__name__}: {first_line})"


def _image_hw(episode: Episode, camera: str, config: GripperLocatorConfig) -> tuple[int, int]:
    frames = episode.images.get(camera)
    return config.image_hw if frames is None else tuple(frames.shape[1:3])


def _detect_all(
    episodes: Sequence[Episode],
    camera: str,
    config: GripperLocatorConfig,
    detector: GripperDetector | None,
    detections: Sequence[np.ndarray | None] | None,
) -> tuple[list[np.ndarray | None], list[str]]:
    """Per-episode (T, 2) fraction detections (None where impossible) and a note for each."""
    if detections is not None:
        if len(detections) != len(episodes):
            raise ValueError(f"got {len(detections)} detection arrays for {len(episodes)} episodes")
        for episode, found in zip(episodes, detections, strict=True):
            if found is not None and np.shape(found) != (len(episode), 2):
                raise ValueError(
                    f"detections of {episode.key} must be ({len(episode)}, 2), got {np.shape(found)}"
                )
        given = [None if d is None else np.asarray(d, np.float32) for d in detections]
        return given, [
            "given detections" if d is not None else "no detections given: pixels left NaN" for d in given
        ]
    if detector is None:
        try:
            detector = load_detector(config)
        except (OSError, ValueError) as error:  # offline without a local copy, or a bad id
            return [None] * len(episodes), [no_detector_note(error)] * len(episodes)
    found, notes = [], []
    for episode in episodes:
        frames = episode.images.get(camera)
        if frames is None:
            found.append(None)
            notes.append(f"episode has no frames of camera {camera!r}: pixels left NaN")
        else:
            found.append(np.asarray(detector.detect(frames).pixels, np.float32))
            notes.append("detector")
    return found, notes


def _project_scene(
    episodes: Sequence[Episode],
    found: Sequence[np.ndarray],
    sizes: Sequence[tuple[int, int]],
    config: GripperLocatorConfig,
) -> list[GripperTrack]:
    """One projection fit over `episodes` (same camera, same image size), then every frame projected."""
    height, width = sizes[0]
    if any(size != (height, width) for size in sizes):
        raise ValueError(f"episodes fitted together must share an image size, got {sorted(set(sizes))}")
    scale = np.array([width, height], dtype=np.float64)
    xyzs = [np.asarray(episode.states[:, :3], np.float64) for episode in episodes]
    fit, inliers = fit_scene_projection(xyzs, [f * scale for f in found], config.projection, config.ransac())
    where = f"{len(episodes)} episode{'s' if len(episodes) > 1 else ''}"
    tracks = []
    for xyz, detections, episode_inliers in zip(xyzs, found, inliers, strict=True):
        detected = np.isfinite(detections).all(axis=1)
        if not fit.ok:
            note = f"{fit.summary()} (on {where}): pixels left NaN"
            tracks.append(GripperTrack(np.full((len(xyz), 2), np.nan, np.float32), detected, fit, note))
            continue
        pixels = (fit.project(xyz) / scale).astype(np.float32)
        pixels[~((pixels >= 0) & (pixels <= 1)).all(axis=1)] = np.nan  # off the image or behind the camera
        lost = int(np.isnan(pixels[:, 0]).sum())
        share = f"{int(episode_inliers.sum())}/{int(detected.sum())}"
        note = f"{fit.summary()} on {where}; {share} of this episode's detections are inliers"
        note += f"; {lost} frames project off the image (NaN)" if lost else ""
        tracks.append(GripperTrack(pixels, detected, fit, note))
    return tracks


def _ecot_track(episode: Episode, detections: np.ndarray, size: tuple[int, int]) -> GripperTrack:
    """ECoT's track of one episode, from its (T, 2) fraction detections on frames of `size` (H, W)."""
    scale = np.array([size[1], size[0]], dtype=np.float64)
    detected = np.isfinite(detections).all(axis=1)
    track = ecot_track(episode.states[:, :3], detections * scale)
    if track.pixels is None:
        return GripperTrack(np.full((len(episode), 2), np.nan, np.float32), detected, None, track.note)
    return GripperTrack((track.pixels / scale).astype(np.float32), detected, None, track.note)


def locate_grippers(
    episodes: Sequence[Episode],
    camera: str = "image_0",
    config: GripperLocatorConfig | None = None,
    detector: GripperDetector | None = None,
    detections: Sequence[np.ndarray | None] | None = None,
) -> list[GripperTrack]:
    """Gripper tracks of several episodes; with `method="projection"` and `fit_scope="scene"` episodes
    sharing `source` share a fit (ECoT's track is always per episode).

    `detections`: per-episode (T, 2) fractions (NaN = missed) to use instead of running a detector.
    `detector`: any `GripperDetector`; by default the config's OWLv2 + SAM is loaded (once).
    """
    config = config or GripperLocatorConfig()
    if config.method == "none":
        return [_nan_track(len(e), "gripper localisation off (method=none)") for e in episodes]
    found, notes = _detect_all(episodes, camera, config, detector, detections)
    tracks: list[GripperTrack | None] = [
        _nan_track(len(e), note) if f is None else None
        for e, f, note in zip(episodes, found, notes, strict=True)
    ]
    if config.method == "ecot":
        for i, f in enumerate(found):
            if f is not None:
                tracks[i] = _ecot_track(episodes[i], f, _image_hw(episodes[i], camera, config))
        return tracks
    if config.method == "detector":
        for i, f in enumerate(found):
            if f is not None:
                detected = np.isfinite(f).all(axis=1)
                tracks[i] = GripperTrack(
                    f, detected, None, f"{notes[i]}: {int(detected.sum())}/{len(f)} frames"
                )
        return tracks
    groups: dict[str, list[int]] = {}
    for i, (episode, f) in enumerate(zip(episodes, found, strict=True)):
        if f is not None:
            groups.setdefault(episode.source if config.fit_scope == "scene" else str(i), []).append(i)
    for members in groups.values():
        sizes = [_image_hw(episodes[i], camera, config) for i in members]
        fitted = _project_scene([episodes[i] for i in members], [found[i] for i in members], sizes, config)
        for i, track in zip(members, fitted, strict=True):
            tracks[i] = track
    return tracks


def locate_gripper(
    episode: Episode,
    camera: str = "image_0",
    config: GripperLocatorConfig | None = None,
    detector: GripperDetector | None = None,
    detections: np.ndarray | None = None,
) -> GripperTrack:
    """Gripper track of one episode (a scene fit then pools only this episode); see `locate_grippers`."""
    given = None if detections is None else [detections]
    return locate_grippers([episode], camera, config, detector, given)[0]
