"""`emma-build-dataset`'s configuration: what to read, how to label, annotate and write it, and where the
work runs (one process, local datatrove workers or Slurm)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot_emma.annotate import AnnotatorConfig
from lerobot_emma.annotate.release import (
    EcotFeaturesConfig,
    ReleasedAnnotationsConfig,
)
from lerobot_emma.gripper import GripperLocatorConfig
from lerobot_emma.labels.segmentation import SEGMENT_SOURCES
from lerobot_emma.objects import ObjectDetectorConfig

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
