"""A checkpoint saved before the package moved into `lerobot_emma/policy/` (issue 35) still loads, through
LeRobot's own factory, and acts as it did: the old code is taken from git history, saves a tiny policy
and its actions on two frames, and this code loads that checkpoint and acts on the same frames."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors
from policy_fixtures import raw_batch

REPO = Path(__file__).resolve().parents[2]
BEFORE_THE_MOVE = "6a3f2fb"  # the last commit with the policy files at the package root
INDICES = [0, 3]
# Run by the old code: a tiny policy as `lerobot-train` builds it, saved as `lerobot-train` saves it.
SAVE = """
import sys, torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from lerobot.utils.collate import lerobot_collate_fn
from lerobot_emma.configuration_emma import EmmaConfig
from lerobot_emma.processor_emma import make_emma_pre_post_processors

root, out, tokenizer = sys.argv[1:4]
dataset = LeRobotDataset("local/bridge_sample_emma", root=root)
torch.manual_seed(0)
config = EmmaConfig(backbone="tiny", tokenizer_path=tokenizer, device="cpu", dtype="float32",
                    push_to_hub=False, max_new_tokens=16)
policy = make_policy(config, ds_meta=dataset.meta).eval()
pre, post = make_emma_pre_post_processors(config, dataset_stats=dataset.meta.stats)
subset = torch.utils.data.Subset(dataset, [int(i) for i in sys.argv[4].split(",")])
batch = next(iter(torch.utils.data.DataLoader(subset, batch_size=len(subset), collate_fn=lerobot_collate_fn)))
with torch.inference_mode():
    actions = post(policy.select_action(pre(batch)))
for part in (policy, pre, post):
    part.save_pretrained(out)
torch.save(actions, f"{out}/expected_actions.pt")
"""


def _old_code(destination: Path) -> Path:
    """The package as it was at `BEFORE_THE_MOVE`, or a skip saying why it cannot be had."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs the git history of the checkout (git and .git)")
    probe = subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{BEFORE_THE_MOVE}^{{commit}}"])
    if probe.returncode:
        pytest.skip(f"commit {BEFORE_THE_MOVE} is not in this clone's history (a shallow clone?)")
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", BEFORE_THE_MOVE, "lerobot_emma", "lerobot_policy_emma"],
        capture_output=True,
        check=True,
    )
    destination.mkdir()
    subprocess.run(["tar", "-x", "-C", str(destination)], input=archive.stdout, check=True)
    return destination


def test_a_checkpoint_saved_before_the_move_loads_and_acts_the_same(
    emma_dataset_root: Path, emma_dataset, llama2_tokenizer_model: Path, tmp_path: Path
):
    old = _old_code(tmp_path / "old")
    checkpoint = tmp_path / "checkpoint"
    env = {**os.environ, "PYTHONPATH": str(old), "HF_HUB_OFFLINE": "1"}
    arguments = [emma_dataset_root, checkpoint, llama2_tokenizer_model, ",".join(map(str, INDICES))]
    command = [sys.executable, "-c", SAVE, *map(str, arguments)]
    saved = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert saved.returncode == 0, saved.stderr[-3000:]

    config = PreTrainedConfig.from_pretrained(checkpoint)  # `--policy.path`, as lerobot-eval loads it
    config.pretrained_path = checkpoint
    policy = make_policy(config, ds_meta=emma_dataset.meta).eval()
    assert type(policy).__module__ == "lerobot_emma.policy.modeling_emma"
    pre, post = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    with torch.inference_mode():
        actions = post(policy.select_action(pre(raw_batch(emma_dataset, INDICES))))
    torch.testing.assert_close(actions, torch.load(checkpoint / "expected_actions.pt"))
