"""The build report (`emma_build_report.json`): the settings that decided the dataset, the skipped episodes,
what the locator, detector and annotator said, and what the released annotations gave and lacked."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from lerobot_emma.annotate.release import (
    ReleaseLookup,
    unmatched_trajectories,
)
from lerobot_emma.convert.config import BuildConfig
from lerobot_emma.episode import EpisodeSource
from lerobot_emma.utils.paths import bridge_rlds_sample_dir

REPORT = "emma_build_report.json"


SEEN_KEYS = "emmaseen_keys.json"  # the input episodes' keys, for the release's "not in the input" count


LISTED = 100  # report lists are cut to this many entries (the counts are whole)


LAST_FRAME_NOTE = (
    "the release's last frame of each trajectory has no sample (it is the last segment's look-ahead "
    "target only): it is not written, and that segment's look-ahead index is the episode's length"
)


def provenance(cfg: BuildConfig, source: EpisodeSource | None = None) -> dict:
    """The settings that decide the dataset's content, for the card and the report."""
    if source is None:
        settings = {key: getattr(cfg, key) for key in ("source", "split")}
        settings["data_dir"] = str(cfg.data_dir or bridge_rlds_sample_dir())
    else:
        settings = dict(source.settings)
    keys = ("cameras", "image_size", "action_mode", "preset", "segments", "motion_style", "num_shards")
    settings.update({key: getattr(cfg, key) for key in keys})
    settings["annotator"] = (
        f"{cfg.annotator.backend} ({cfg.annotator.model_name})"
        + (", with ECoT move reasons" if cfg.annotator.move_reasoning else "")
        if cfg.annotate
        else "none"
    )
    locator = cfg.gripper_locator
    settings["gripper_locator"] = locator.method
    if locator.method != "none":  # which mask pixel the detections took
        settings["gripper_pixel_rule"] = locator.pixel_rule if locator.use_sam else "box"
    settings["object_detector"] = cfg.object_detector.method
    if cfg.annotations.source != "none":
        settings["annotations"] = f"{cfg.annotations.source} {cfg.annotations.tag} ({cfg.annotations.file()})"
    if cfg.ecot_features.path is not None:
        settings["ecot_features"] = str(cfg.ecot_features.path)
    return settings


def tallies(converted: list[dict]) -> dict[str, Counter]:
    """The report's counts over converted episodes (manifest entries): what the gripper locator and the
    annotator said (in how many episodes), and how many frames have each ECoT value unknown (ECoT's `""`)."""
    return {
        "gripper_notes": Counter(item["gripper"] for item in converted if "gripper" in item),
        "annotation_notes": Counter(item["annotation"] for item in converted if "annotation" in item),
        "objects_notes": Counter(item["objects"] for item in converted if "objects" in item),
        "ecot_unknown_frames": sum((Counter(item.get("ecot_unknown", {})) for item in converted), Counter()),
    }


def release_frames(converted: list[dict]) -> Counter:
    """The release's per-frame counts (`ReleasedEpisode.counts`) summed over converted episodes."""
    return sum((Counter(item["release"]) for item in converted if "release" in item), Counter())


def seen_keys(manifests: list[dict]) -> list[str]:
    """The keys of the input episodes these parts read (converted, or skipped once read)."""
    items = [item for m in manifests for item in m["converted"] + m["skipped"]]
    return sorted({item["key"] for item in items if "key" in item})


def _listed(values: list[str]) -> dict:
    return {"count": len(values), "first": values[:LISTED]}


def release_report(release: ReleaseLookup, converted: list[dict], seen: list[str], counts: Counter) -> dict:
    """The report's `release` section: what the releases gave, what they lacked and what was rejected."""
    indexes = {"emma_x": release.emma_x, "ecot_features": release.ecot}
    files = {
        name: {
            "file": index.meta["source"],
            **{k: int(index.meta[k]) for k in ("records", "rejected", "duplicates")},
        }
        for name, index in indexes.items()
        if index is not None
    }
    rejected = [
        line for index in indexes.values() if index is not None for line in index.unkeyed_rejections()
    ]
    return {
        "files": files,
        "frames": dict(counts),
        "input_episodes_not_in_the_release": _listed([i["key"] for i in converted if "release" not in i]),
        "release_trajectories_not_in_the_input": _listed(list(unmatched_trajectories(release, set(seen)))),
        "rejected_without_a_trajectory_key": _listed(rejected),
        "last_frame": LAST_FRAME_NOTE,
    }


def read_report(root: Path) -> dict:
    return json.loads((root / REPORT).read_text())


def read_seen_keys(root: Path) -> list[str]:
    return json.loads((root / SEEN_KEYS).read_text())


def merged_release(reports: list[dict], release: ReleaseLookup, seen: list[str]) -> dict:
    """The shards' `release` sections as one, recounted against all the shards' input episodes."""
    sections = [report.get("release", {}) for report in reports]
    frames = sum((Counter(section.get("frames", {})) for section in sections), Counter())
    merged = release_report(release, [], seen, frames)
    lacking = [section.get("input_episodes_not_in_the_release", {}) for section in sections]
    merged["input_episodes_not_in_the_release"] = {
        "count": sum(part.get("count", 0) for part in lacking),
        "first": [key for part in lacking for key in part.get("first", [])][:LISTED],
    }
    return merged
