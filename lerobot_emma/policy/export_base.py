"""`emma-export-base`: an OpenVLA-layout checkpoint (folder or Hub id) or `tiny` -> a LeRobot Emma checkpoint.

`lerobot-train --peft.*` puts adapters on the LeRobot policy checkpoint named by `--policy.path`, and
`lerobot-eval` later loads that checkpoint under them, so an HF backbone must first become one. This
writes it once: `config.json` (type `emma`), `model.safetensors` (every weight; its metadata holds the
backbone's architecture, so `EmmaPolicy.from_pretrained` builds the backbone empty and reads no other
file), and the pre/post-processors.

    emma-export-base --backbone=openvla/openvla-7b --output_dir=outputs/bases/openvla-7b \\
        --dataset.repo_id=<you>/bridge_emma --dataset.root=outputs/datasets/bridge_emma
    lerobot-train --policy.path=outputs/bases/openvla-7b --peft.r=32 --dataset.repo_id=<you>/bridge_emma ...

For a zero-shot evaluation of a released checkpoint, `--policy.preset=emma_x_release|openvla_release|
openvla_libero_release` runs it as its authors do, its actions un-normalised with its own `norm_stats`
(`--policy.action_statistics=checkpoint --policy.unnorm_key=...`); `emma-eval-released` wraps it.

With `--dataset.*` the config gets the dataset's features and the processors its statistics. Without,
they carry none, and `lerobot-train --policy.path` fills in the features and the (un)normaliser's
statistics from its own dataset; the Emma steps need none (they carry the raw gripper around the
normaliser), so either way the gripper stays raw, as OpenVLA keeps it.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.modeling_emma import EmmaPolicy
from lerobot_emma.policy.processor_emma import make_emma_pre_post_processors
from lerobot_emma.utils.cli import parse_config


@dataclass
class ExportDatasetConfig:
    # Repo id of the dataset: with `root` only a label (default `local/<root folder name>`), without it
    # the Hub dataset (its metadata is downloaded).
    repo_id: str = ""
    # Local LeRobotDataset folder (holding meta/info.json).
    root: Path | None = None

    @property
    def given(self) -> bool:
        return bool(self.repo_id or self.root)

    @property
    def resolved_repo_id(self) -> str:
        return self.repo_id or f"local/{Path(self.root).name}"


@dataclass
class ExportConfig:
    """Write an OpenVLA-layout backbone (or `tiny`) as a LeRobot Emma checkpoint: the base that
    `lerobot-train --policy.path=<output_dir> --peft.r=...` fine-tunes with adapters."""

    # The backbone: an OpenVLA / Emma-X checkpoint folder in the HF layout, a Hub repo id
    # (`openvla/openvla-7b`, `declare-lab/Emma-X`), or `tiny` (the seeded random test model).
    backbone: str = ""
    # Folder to write the LeRobot checkpoint to: absent or empty, unless --overwrite=true.
    output_dir: Path | None = None
    # Write into a non-empty --output_dir, replacing the files of an earlier export.
    overwrite: bool = False
    # Optional: the dataset whose features and statistics the checkpoint gets (the one you will fine-tune
    # on); without it `lerobot-train --policy.path` fills both in from its own dataset.
    dataset: ExportDatasetConfig = field(default_factory=ExportDatasetConfig)
    # Other policy fields written to config.json, e.g. --policy.dtype=float32 (the saved weights' dtype)
    # or --policy.cot_format=openvla; `lerobot-train --policy.path=... --policy.<field>=...` can still
    # change them. The backbone is --backbone, and push_to_hub is saved false (a base is not pushed
    # by the runs that fine-tune it unless they ask to).
    policy: EmmaConfig = field(default_factory=EmmaConfig)


def check(cfg: ExportConfig) -> Path:
    """The output folder, after refusing what would not give a `--peft` base."""
    if not cfg.backbone:
        raise ValueError("--backbone is required: an OpenVLA-layout checkpoint folder, a Hub id, or tiny")
    if cfg.policy.backbone not in (cfg.backbone, EmmaConfig.backbone):
        raise ValueError(
            f"--policy.backbone={cfg.policy.backbone!r} differs from --backbone={cfg.backbone!r}"
        )
    if cfg.output_dir is None:
        raise ValueError("--output_dir is required")
    output = Path(cfg.output_dir)
    if output.exists() and (not output.is_dir() or any(output.iterdir())) and not cfg.overwrite:
        raise ValueError(f"{output} exists and is not an empty folder (--overwrite=true writes into it)")
    if cfg.policy.lora_rank or cfg.policy.use_peft:
        raise ValueError(
            "a base for --peft holds no adapters: drop --policy.lora_rank / --policy.use_peft (internal LoRA "
            "trains from the backbone directly: lerobot-train --policy.type=emma --policy.lora_rank=32)"
        )
    root = cfg.dataset.root
    if root is not None and not (Path(root) / "meta" / "info.json").is_file():
        raise ValueError(f"--dataset.root={root} is not a LeRobotDataset folder (no meta/info.json)")
    return output


def dataset_metadata(dataset: ExportDatasetConfig) -> LeRobotDatasetMetadata | None:
    if not dataset.given:
        return None
    return LeRobotDatasetMetadata(dataset.resolved_repo_id, root=dataset.root)


def export_base(cfg: ExportConfig) -> Path:
    """Build the policy from the backbone (features from the dataset, if any) and save it with its
    processors, as `lerobot-train` leaves a checkpoint; returns the folder."""
    output = check(cfg)
    config = cfg.policy
    config.backbone, config.push_to_hub = cfg.backbone, False
    meta = dataset_metadata(cfg.dataset)
    policy = make_policy(config, ds_meta=meta) if meta else EmmaPolicy(config)
    preprocessor, postprocessor = make_emma_pre_post_processors(
        config, dataset_stats=meta.stats if meta else None
    )
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(output)
    return output


def next_step(output: Path, cfg: ExportConfig) -> str:
    """What to run next: `lerobot-eval` for a checkpoint kept in its own action statistics (a preset's
    zero-shot run; `lerobot-train` would replace them with its dataset's), else the `lerobot-train`
    command that fine-tunes the export with adapters."""
    if cfg.policy.action_statistics == "checkpoint":
        return (
            f"evaluate it as released: lerobot-eval --policy.path={output} --env.type=simpler_bridge ... "
            "(to fine-tune, export without the preset / checkpoint statistics)"
        )
    dataset = cfg.dataset
    flags = [f"--policy.path={output}", "--peft.r=32"]
    flags.append(f"--dataset.repo_id={dataset.resolved_repo_id if dataset.given else '<dataset>'}")
    if dataset.root:
        flags.append(f"--dataset.root={dataset.root}")
    return "lerobot-train " + " ".join(flags) + " --output_dir=<run folder>"


def main(args: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING)
    cfg = parse_config(ExportConfig, args, prog="emma-export-base")
    try:
        output = export_base(cfg)
    except ValueError as error:
        raise SystemExit(f"emma-export-base: {error}") from None
    size = (output / "model.safetensors").stat().st_size
    print(f"{cfg.backbone} -> {output} (model.safetensors {size / 1e6:.1f} MB, config.json, processors)")
    print(f"next:\n  {next_step(output, cfg)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
