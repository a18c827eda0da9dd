"""Stage 3: `lerobot-train` per variant, with the same data, seed, steps and schedule for every one."""

from __future__ import annotations

import json
import shutil

from lerobot_emma.study.common import REPO_ID, Study, normalization_mapping, slug


def train(study: Study, variant: str, flags: list[str]) -> float:
    """`lerobot-train` for one variant (`flags`: its policy flags); its wall time (from the saved record
    when the variant is already trained)."""
    folder = study.run_dir / "train" / slug(variant)
    record = folder / "emma_study_train.json"
    if study.checkpoint(variant).is_dir() and record.exists():
        print(f"[train] {variant}, seed {study.train_seed}: checkpoint exists: kept")
        return json.loads(record.read_text())["train_s"]
    shutil.rmtree(folder, ignore_errors=True)  # an interrupted run: lerobot-train wants a fresh folder
    a = study.args
    print(
        f"[train] {variant}, seed {study.train_seed}: lerobot-train, {a.steps} steps of batch {a.batch_size}"
    )
    seconds = study.run(
        [
            *study.command("lerobot-train"),
            "--policy.type=emma",
            f"--policy.backbone={a.backbone}",
            f"--policy.tiny_layers={a.tiny_layers}",
            f"--policy.tiny_patch_size={a.tiny_patch_size}",
            f"--policy.dtype={a.dtype}",
            f"--policy.device={a.device}",
            f"--policy.lora_rank={a.lora_rank}",
            "--policy.push_to_hub=false",
            f"--policy.optimizer_lr={a.lr}",
            f"--policy.scheduler_decay_steps={a.steps}",
            f"--policy.scheduler_warmup_steps={min(a.warmup_steps, a.steps)}",
            f"--policy.action_input_noise_bins={a.action_input_noise_bins}",
            f"--policy.focal_gamma={a.focal_gamma}",
            f"--policy.normalization_mapping={json.dumps(normalization_mapping(a.action_normalization))}",
            *flags,
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={study.demos}",
            f"--batch_size={a.batch_size}",
            f"--steps={a.steps}",
            f"--save_freq={a.steps}",
            f"--log_freq={max(1, a.steps // 20)}",
            f"--num_workers={a.num_workers}",
            f"--seed={study.train_seed}",
            f"--output_dir={folder}",
        ],
        study.run_dir / "logs" / f"train_{slug(variant)}.log",
    )
    record.write_text(json.dumps({"train_s": seconds}))
    return seconds
