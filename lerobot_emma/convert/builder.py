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
from dataclasses import dataclass, field, replace
from pathlib import Path

from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_emma import schema
from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.annotate.release import (
    EcotFeaturesConfig,
    ReleasedAnnotationsConfig,
    ReleaseLookup,
    open_lookup,
    unmatched_trajectories,
)
from lerobot_emma.bridge import iter_raw_candidates, iter_rlds_candidates
from lerobot_emma.convert.card import card_kwargs, write_card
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
from lerobot_emma.episode import EpisodeCandidate, EpisodeSource
from lerobot_emma.gripper import GripperLocatorConfig
from lerobot_emma.labels import LabelConfig
from lerobot_emma.labels.segmentation import SEGMENT_SOURCES
from lerobot_emma.objects import ObjectDetectorConfig
from lerobot_emma.paths import bridge_rlds_sample_dir
from lerobot_emma.progress import progress

REPORT = "emma_build_report.json"
MANIFEST = "emma_part.json"
SEEN_KEYS = "emma_seen_keys.json"  # the input episodes' keys, for the release's "not in the input" count
RELEASE_STATISTICS = "meta/emma_x_release_statistics.json"
LISTED = 100  # report lists are cut to this many entries (the counts are whole)
LAST_FRAME_NOTE = (
    "the release's last frame of each trajectory has no sample (it is the last segment's look-ahead "
    "target only): it is not written, and that segment's look-ahead index is the episode's length"
)
EXECUTORS = ("local", "slurm")


@dataclass
class SlurmConfig:
    """sbatch settings of `--executor=slurm` (each shard task, and the merge and push jobs after it)."""

    # Partition the jobs run on (required: clusters name theirs differently).
    partition: str | None = None
    # CPUs and memory per task: a shard task runs the gripper detector and the annotator's threads.
    cpus_per_task: int = 4
    mem_per_cpu_gb: int = 4
    # Wall-clock limit per job (sbatch's --time).
    time: str = "12:00:00"
    qos: str = "normal"
    job_name: str = "emma_build"
    # Shell line that activates the Python environment in a job; None = the environment this command
    # runs in (`source <venv>/bin/activate`).
    env_command: str | None = None
    # More sbatch directives, e.g. '--slurm.sbatch_args={"account": "robotics", "constraint": "cpu"}'.
    sbatch_args: dict[str, str] = field(default_factory=dict)


@dataclass
class BuildConfig:
    # Input format: `rlds` (TFDS `bridge_dataset` 1.0.0 shards) or `raw` (BridgeV2 JPEG + pickle folders).
    source: str = "rlds"
    # Input folder: the RLDS folder with dataset_info.json, or the root above the raw `*/raw/traj_group*`
    # folders. Default: the shared real BridgeV2 sample.
    data_dir: Path | None = None
    # RLDS split to read.
    split: str = "train"
    # Output dataset folder (with several shards: one `shard-XXXXX-of-YYYYY` dataset per shard inside it).
    root: Path = Path("outputs/datasets/bridge_emma")
    # Hub repository id of the dataset (used for metadata, and for the push).
    repo_id: str = "local/bridge_emma"
    # Cameras to write as `observation.images.<name>`; an episode lacking one (all black) is skipped.
    cameras: list[str] = field(default_factory=lambda: ["image_0"])
    # Resize images to this square size (PIL LANCZOS, as Bridge's conversion did); None keeps the size.
    image_size: int | None = None
    # Store cameras as MP4 video (LeRobot's default codec settings) instead of PNG frames in the parquet.
    use_videos: bool = True
    # `raw`: the recorded action (continuous gripper); `relabelled`: OpenVLA's `bridge_orig` transform,
    # state differences + binarised gripper, which drops each episode's last frame.
    action_mode: str = "raw"
    # Label settings: segmentation preset (`paper` or `emma_x_release`) and motion-plan wording.
    preset: str = "paper"
    # What cuts the segments besides the gripper: `hdbscan` (the preset's clusters of the end-effector pose)
    # or `phases`, the recording's own phase per frame (`emma-record-expert`'s scripted demos, whose 1-6
    # frames a phase HDBSCAN does not cut the same way twice). An episode without phases is skipped.
    segments: str = "hdbscan"
    motion_style: str = "emma_x"
    # Skip episodes without a language instruction (Emma's prompt needs one).
    skip_no_instruction: bool = True
    # Fill the subtask / reason columns per segment (`--annotate=false` leaves them empty) with this
    # annotator: `--annotator.backend=heuristic|openai|gemini`, see `AnnotatorConfig`. An episode whose
    # annotation fails is skipped and reported. Remote backends cache answers in `<root>.vlm_cache.sqlite`.
    annotate: bool = True
    annotator: AnnotatorConfig = field(default_factory=AnnotatorConfig)
    # Released annotations instead of annotating afresh (docs/dataset.md, "Train on the released Emma-X
    # data"): `--annotations.source=emma_x_gcot --annotations.path=<second_version.json or folder>
    # --annotations.tag=aug_multiple_policy` gives the Emma columns the release's text, segments and
    # pixels; `--ecot_features.path=<embodied_features_bridge.json>` gives the ECoT columns ECoT's tags
    # and both formats ECoT's gripper track. An episode keeps the release's frames only. The annotator
    # and gripper locator then fill only what the releases lack, and the report counts what they did.
    annotations: ReleasedAnnotationsConfig = field(default_factory=ReleasedAnnotationsConfig)
    ecot_features: EcotFeaturesConfig = field(default_factory=EcotFeaturesConfig)
    # With released annotations: skip input episodes neither release has (default: label and annotate
    # them here as configured, which the report lists).
    skip_unreleased: bool = False
    # Fill the gripper-pixel columns: `--gripper_locator.method=ecot|projection|detector|none` (OWLv2 + SAM
    # detections; `ecot`, the default, is ECoT's track and mask pixel rule, which Emma-X's and ECoT's
    # released pixels are; `projection` our camera fit); see GripperLocatorConfig.
    gripper_locator: GripperLocatorConfig = field(default_factory=GripperLocatorConfig)
    # Boxes for ECoT's VISIBLE OBJECTS where the source has none: `--object_detector.method=owlv2` detects
    # the instruction's object and target in every frame of the first camera; see ObjectDetectorConfig.
    object_detector: ObjectDetectorConfig = field(default_factory=ObjectDetectorConfig)
    # Sharding: this job writes the episodes whose ordinal modulo num_shards equals shard_index.
    num_shards: int = 1
    shard_index: int = 0
    # Orchestration (`lerobot_emma.convert.scale`, needs the `scale` extra): `local` or `slurm` runs the
    # num_shards shard builds as datatrove tasks, then merges them into `root`, then pushes (with
    # --push_to_hub), each step depending on the one before. Rerunning the same command redoes only the
    # unfinished tasks, and a task resumes its own shard's parts. None = this process builds one shard.
    executor: str | None = None
    # Shard tasks running at once (local: processes; slurm: array jobs at once, -1 = no limit). The
    # annotator's concurrency and requests_per_minute are shared among them.
    workers: int = 1
    # datatrove's logs and completion markers; None = `<root>.datatrove`.
    logging_dir: Path | None = None
    slurm: SlurmConfig = field(default_factory=SlurmConfig)
    # Episodes per part (the unit of atomic writes and of work lost when killed).
    episodes_per_part: int = 100
    # Convert only the first N episodes of this shard (None = all).
    limit: int | None = None
    # Continue an interrupted run in the same root; `overwrite` deletes a previous one instead.
    resume: bool = False
    overwrite: bool = False
    # Upload the finished dataset with LeRobot's `push_to_hub` (needs a Hub token and network).
    push_to_hub: bool = False
    private: bool = False

    def __post_init__(self) -> None:
        if self.source not in ("rlds", "raw"):
            raise ValueError(f"source must be 'rlds' or 'raw', got {self.source!r}")
        if self.action_mode not in ("raw", "relabelled"):
            raise ValueError(f"action_mode must be 'raw' or 'relabelled', got {self.action_mode!r}")
        if self.segments not in SEGMENT_SOURCES:
            raise ValueError(f"segments must be 'hdbscan' or 'phases', got {self.segments!r}")
        if not 0 <= self.shard_index < self.num_shards:
            raise ValueError(f"shard_index must be in [0, {self.num_shards}), got {self.shard_index}")
        if self.episodes_per_part < 1:
            raise ValueError(f"episodes_per_part must be >= 1, got {self.episodes_per_part}")
        if not self.cameras:
            raise ValueError("cameras must name at least one camera, e.g. ['image_0']")
        if self.resume and self.overwrite:
            raise ValueError("choose one of resume and overwrite")
        if self.executor is not None and self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS} or None, got {self.executor!r}")
        if self.executor and self.shard_index:
            raise ValueError("with --executor every shard is a task: leave shard_index at 0")
        if self.workers < 1 and not (self.workers == -1 and self.executor == "slurm"):
            raise ValueError(f"workers must be >= 1 (-1: no limit, slurm only), got {self.workers}")
        if self.executor == "slurm" and not self.slurm.partition:
            raise ValueError("--executor=slurm needs --slurm.partition=<your cluster's partition>")

    @property
    def dataset_root(self) -> Path:
        if self.num_shards == 1:
            return self.root
        return self.root / f"shard-{self.shard_index:05d}-of-{self.num_shards:05d}"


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


def _seen_keys(manifests: list[dict]) -> list[str]:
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
    seen = _seen_keys(manifests)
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


def read_report(root: Path) -> dict:
    return json.loads((root / REPORT).read_text())


def read_seen_keys(root: Path) -> list[str]:
    return json.loads((root / SEEN_KEYS).read_text())


def _merged_release(reports: list[dict], release: ReleaseLookup, seen: list[str]) -> dict:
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
    section = None if release is None else _merged_release(reports, release, seen)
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
