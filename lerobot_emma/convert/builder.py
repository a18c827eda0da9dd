"""BridgeV2 -> LeRobotDataset v3 with the Emma columns, resumable and sharded.

Episodes are written in *parts*: small LeRobot datasets under `<root>.parts/`, each finalised in a
`.partial` folder and renamed into place, so a killed run never leaves a half-written episode behind.
`--resume` deletes unfinished parts and skips the episodes the finished ones hold (their source ordinals
are in each part's manifest). At the end the parts are merged with LeRobot's `aggregate_datasets` into
`<root>`, again via a `.partial` folder, with the dataset card and a JSON report of skipped episodes.
Folders are deleted the same way round: renamed aside first (`.discarded`), then removed, so a run killed
while deleting never leaves a part without its manifest or a dataset without its files.

The episodes come from the BridgeV2 reader `cfg.source` names, or from an `EpisodeSource` passed to
`build` (simulator rollouts, `lerobot_emma.envs.recorder`); either way they go through the same label ->
gripper -> annotate -> write stages.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma import schema
from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.annotate.release import (
    ReleaseLookup,
    open_lookup,
)
from lerobot_emma.bridge import iter_raw_candidates, iter_rlds_candidates
from lerobot_emma.convert.card import card_kwargs, write_card
from lerobot_emma.convert.config import BuildConfig
from lerobot_emma.convert.episodes import (
    EpisodeSettings,
    PreparedEpisode,
    SkipEpisode,
    SkippedEpisode,
    annotated_stream,
    gripper_stream,
    objects_stream,
    prepared_stream,
)
from lerobot_emma.convert.finish import finish_dataset
from lerobot_emma.convert.frames import extra_features
from lerobot_emma.convert.report import (
    REPORT,
    SEEN_KEYS,
    merged_release,
    provenance,
    read_report,
    read_seen_keys,
    release_frames,
    release_report,
    seen_keys,
    tallies,
)
from lerobot_emma.episode import EpisodeCandidate, EpisodeSource
from lerobot_emma.labels import LabelConfig
from lerobot_emma.utils.paths import bridge_rlds_sample_dir
from lerobot_emma.utils.progress import progress

MANIFEST = "emma_part.json"
RELEASE_STATISTICS = "meta/emma_x_release_statistics.json"


@dataclass
class BuildSummary:
    root: Path
    converted: int
    skipped: list[dict]

    @property
    def by_reason(self) -> dict[str, int]:
        return dict(Counter(item["category"] for item in self.skipped))


def _partial(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def _discarded(path: Path) -> Path:
    return path.with_name(path.name + ".discarded")


def discard(path: Path) -> None:
    """Delete a folder in one atomic step as readers see it (a rename), then remove its files."""
    if not path.exists():
        return
    doomed = _discarded(path)
    shutil.rmtree(doomed, ignore_errors=True)  # what a killed run left
    os.replace(path, doomed)
    shutil.rmtree(doomed)


def _candidates(cfg: BuildConfig, source: EpisodeSource | None) -> Iterator[EpisodeCandidate]:
    if source is not None:
        found = source.candidates()
    elif cfg.source == "rlds":
        found = iter_rlds_candidates(cfg.data_dir or bridge_rlds_sample_dir(), cfg.split)
    else:
        found = iter_raw_candidates(cfg.data_dir or bridge_rlds_sample_dir())
    return (c for c in found if c.ordinal % cfg.num_shards == cfg.shard_index)


class PartWriter:
    """One part: a LeRobot dataset (created at its first episode) in a `.partial` folder until committed."""

    def __init__(self, path: Path, cfg: BuildConfig):
        self.path, self.cfg = path, cfg
        self.work = _partial(path)
        shutil.rmtree(self.work, ignore_errors=True)
        self.dataset: LeRobotDataset | None = None
        self.extras: dict[str, dict] = {}  # columns beyond the schema's, fixed by the first episode
        self.manifest: dict[str, list] = {"converted": [], "skipped": []}

    def __len__(self) -> int:
        return len(self.manifest["converted"]) + len(self.manifest["skipped"])

    def add(self, prepared: PreparedEpisode, frames: list[dict]) -> None:
        candidate, episode = prepared.candidate, prepared.episode
        shapes = {name: frames[0][f"{schema.IMAGE_PREFIX}{name}"].shape[:2] for name in self.cfg.cameras}
        extras = extra_features(episode)
        if self.dataset is None:
            self.extras = extras
            self.dataset = LeRobotDataset.create(
                repo_id=self.cfg.repo_id,
                fps=schema.BRIDGE_FPS,
                features={**schema.dataset_features(shapes, self.cfg.use_videos), **extras},
                root=self.work,
                robot_type=schema.ROBOT_TYPE,
                use_videos=self.cfg.use_videos,
            )
        expected = {
            n: tuple(self.dataset.meta.features[f"{schema.IMAGE_PREFIX}{n}"]["shape"][:2]) for n in shapes
        }
        if shapes != expected:
            raise SkipEpisode("image size mismatch", f"{episode.key}: {shapes}, dataset has {expected}")
        if extras != self.extras:
            raise SkipEpisode(
                "column mismatch", f"{episode.key}: {sorted(extras)}, part has {sorted(self.extras)}"
            )
        for frame in frames:
            self.dataset.add_frame(frame)
        self.dataset.save_episode()
        entry = {
            "ordinal": candidate.ordinal,
            "key": episode.key,
            "frames": len(frames),
            "where": candidate.where,
        }
        if prepared.gripper_note:
            entry["gripper"] = prepared.gripper_note
        if prepared.annotation_note:
            entry["annotation"] = prepared.annotation_note
        if prepared.objects_note:
            entry["objects"] = prepared.objects_note
        if prepared.release is not None:
            entry["release"] = dict(prepared.release.counts)
        unknown = {column: sum(frame[column] == "" for frame in frames) for column in schema.ECOT_COLUMNS}
        entry["ecot_unknown"] = {column: n for column, n in unknown.items() if n}
        self.manifest["converted"].append(entry)

    def skip(self, candidate: EpisodeCandidate, error: SkipEpisode) -> None:
        entry = {"ordinal": candidate.ordinal, "where": candidate.where, "category": error.category}
        entry["reason"] = str(error)
        if error.key is not None:
            entry["key"] = error.key
        self.manifest["skipped"].append(entry)

    def commit(self) -> None:
        if self.dataset is not None:
            self.dataset.finalize()
        self.work.mkdir(parents=True, exist_ok=True)
        (self.work / MANIFEST).write_text(json.dumps(self.manifest, indent=1))
        os.replace(self.work, self.path)


def _committed_parts(parts_dir: Path) -> list[Path]:
    return sorted(p for p in parts_dir.glob("part-*") if not p.name.endswith(".partial"))


def _manifests(parts: list[Path]) -> list[dict]:
    return [json.loads((part / MANIFEST).read_text()) for part in parts]


def _prepare(cfg: BuildConfig, parts_dir: Path) -> None:
    root = cfg.dataset_root
    existing = root.exists() or parts_dir.exists()
    if existing and cfg.overwrite:
        discard(root)
        discard(parts_dir)
    elif existing and not cfg.resume:
        raise FileExistsError(
            f"{root} (or {parts_dir.name}) exists: pass --resume=true to continue or --overwrite=true"
        )
    parts_dir.mkdir(parents=True, exist_ok=True)
    for stale in parts_dir.glob("*.partial"):  # a part the previous run did not finish
        shutil.rmtree(stale)


def release_lookup(cfg: BuildConfig) -> ReleaseLookup | None:
    """The configured releases' indexes (built on first use), or None."""
    trailing = 1 if cfg.action_mode == "relabelled" else 0  # relabelling drops an episode's last step
    return open_lookup(cfg.annotations, cfg.ecot_features, trailing)


def _settings(cfg: BuildConfig, release: ReleaseLookup | None) -> EpisodeSettings:
    return EpisodeSettings(
        cameras=tuple(cfg.cameras),
        image_size=cfg.image_size,
        action_mode=cfg.action_mode,
        skip_no_instruction=cfg.skip_no_instruction,
        labels=LabelConfig.preset(cfg.preset, cfg.motion_style, source=cfg.segments),  # type: ignore[arg-type]
        release=release,
        skip_unreleased=cfg.skip_unreleased,
    )


def _annotator(cfg: BuildConfig) -> AnnotatorConfig | None:
    """The annotator, with a cache next to the dataset for remote backends so reruns never pay twice."""
    if not cfg.annotate:
        return None
    if cfg.annotator.backend != "heuristic" and cfg.annotator.cache_path is None:
        return replace(
            cfg.annotator, cache_path=cfg.dataset_root.with_name(cfg.dataset_root.name + ".vlm_cache.sqlite")
        )
    return cfg.annotator


def write_parts(
    cfg: BuildConfig,
    parts_dir: Path,
    source: EpisodeSource | None = None,
    release: ReleaseLookup | None = None,
) -> None:
    """Convert this shard's episodes into committed parts, skipping those earlier parts already hold."""
    manifests = _manifests(_committed_parts(parts_dir))
    done = {item["ordinal"] for m in manifests for item in m["converted"] + m["skipped"]}
    converted = sum(len(m["converted"]) for m in manifests)
    next_part = len(manifests)
    part = PartWriter(parts_dir / f"part-{next_part:06d}", cfg)
    todo = (c for c in _candidates(cfg, source) if c.ordinal not in done)
    prepared = gripper_stream(
        prepared_stream(todo, _settings(cfg, release)), cfg.gripper_locator, cfg.cameras[0]
    )
    prepared = objects_stream(prepared, cfg.object_detector, cfg.cameras[0])
    stream = annotated_stream(prepared, _annotator(cfg))
    with progress(desc=f"building {cfg.dataset_root.name}", unit="episode") as bar:
        for item in stream:
            if cfg.limit is not None and converted >= cfg.limit:
                break
            if isinstance(item, SkippedEpisode):
                part.skip(item.candidate, item.error)
            else:
                try:
                    part.add(*item)
                    converted += 1
                except SkipEpisode as error:
                    part.skip(item[0].candidate, error)
            bar.update()
            bar.set_postfix(converted=converted, skipped=bar.n - converted, refresh=False)
            if len(part) >= cfg.episodes_per_part:
                part.commit()
                next_part += 1
                part = PartWriter(parts_dir / f"part-{next_part:06d}", cfg)
    if len(part):
        part.commit()


def assemble(
    parts: list[Path],
    root: Path,
    repo_id: str,
    settings: dict,
    skipped: list[dict],
    counts: dict[str, Counter],
    release: dict | None = None,
    seen: list[str] | None = None,
    statistics: Path | None = None,
) -> int:
    """Merge parts (or shards) into `root` atomically, with `counts` (`tallies`) and the `release`
    section (`release_report`) in the report, the input's episode keys (`seen`) beside it and the
    release's `statistics` in the metadata; returns the number of episodes in it."""
    with_data = [p for p in parts if (p / "meta" / "info.json").exists()]
    work = _partial(root)
    shutil.rmtree(work, ignore_errors=True)
    if with_data:
        aggregate_datasets(
            repo_ids=[repo_id] * len(with_data), aggr_repo_id=repo_id, roots=with_data, aggr_root=work
        )
        finish_dataset(work)
        write_card(work, repo_id, settings)
        if statistics is not None:
            shutil.copyfile(statistics, work / RELEASE_STATISTICS)
    work.mkdir(parents=True, exist_ok=True)
    episodes = LeRobotDataset(repo_id, root=work).meta.total_episodes if with_data else 0
    report = {
        "settings": settings,
        "converted": episodes,
        "skipped": len(skipped),
        "skipped_by_reason": dict(Counter(s["category"] for s in skipped)),
        "skipped_episodes": skipped,
        **{name: dict(count) for name, count in counts.items()},
    }
    if release is not None:
        report["release"] = release
    (work / REPORT).write_text(json.dumps(report, indent=1, ensure_ascii=False))
    if seen is not None:
        (work / SEEN_KEYS).write_text(json.dumps(seen))
    discard(root)  # a resumed run re-assembles from its parts
    os.replace(work, root)
    return episodes


def build(cfg: BuildConfig, source: EpisodeSource | None = None) -> BuildSummary:
    """Convert, label and write this shard's episodes (from `source` when given, else the reader
    `cfg.source` names); see the module docstring for the layout."""
    root = cfg.dataset_root
    parts_dir = root.with_name(root.name + ".parts")
    for leftover in (_discarded(root), _discarded(parts_dir)):  # a run killed while deleting
        shutil.rmtree(leftover, ignore_errors=True)
    if cfg.resume and (root / REPORT).exists() and not parts_dir.exists():
        report = read_report(root)  # finished earlier: nothing to resume
        return BuildSummary(root, report["converted"], report["skipped_episodes"])
    _prepare(cfg, parts_dir)
    release = release_lookup(cfg)
    write_parts(cfg, parts_dir, source, release)
    parts = _committed_parts(parts_dir)
    manifests = _manifests(parts)
    skipped = [item for m in manifests for item in m["skipped"]]
    converted_items = [item for m in manifests for item in m["converted"]]
    counts = tallies(converted_items)
    seen = seen_keys(manifests)
    section = (
        None
        if release is None
        else release_report(release, converted_items, seen, release_frames(converted_items))
    )
    statistics = cfg.annotations.statistics() if cfg.annotations.source != "none" else None
    converted = assemble(
        parts,
        root,
        cfg.repo_id,
        provenance(cfg, source),
        skipped,
        counts,
        section,
        None if release is None else seen,
        statistics,
    )
    if converted:
        discard(parts_dir)  # everything is in the dataset now
    if cfg.push_to_hub and converted:
        push(root, cfg, source)
    return BuildSummary(root, converted, skipped)


def push(root: Path, cfg: BuildConfig, source: EpisodeSource | None = None) -> None:
    """Upload with LeRobot's own `push_to_hub`, with the same card as the local README."""
    card = card_kwargs(provenance(cfg, source))
    LeRobotDataset(cfg.repo_id, root=root).push_to_hub(private=cfg.private, **card)


def merge(
    inputs: list[Path], output: Path, repo_id: str, release: ReleaseLookup | None = None
) -> BuildSummary:
    """Combine shard datasets (each built with `build`) into one, with their reports merged (with the
    `release` section recounted over all shards when the build used one)."""
    reports = [read_report(path) for path in inputs]
    skipped = [item for report in reports for item in report["skipped_episodes"]]
    settings = {**reports[0]["settings"], "merged_from": [str(path) for path in inputs]}
    counts = {
        name: sum((Counter(report.get(name, {})) for report in reports), Counter()) for name in tallies([])
    }
    seen = sorted({key for path in inputs if (path / SEEN_KEYS).exists() for key in read_seen_keys(path)})
    section = None if release is None else merged_release(reports, release, seen)
    statistics = next((p / RELEASE_STATISTICS for p in inputs if (p / RELEASE_STATISTICS).exists()), None)
    converted = assemble(
        inputs,
        output,
        repo_id,
        settings,
        skipped,
        counts,
        section,
        None if release is None else seen,
        statistics,
    )
    return BuildSummary(output, converted, skipped)
