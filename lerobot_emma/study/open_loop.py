"""Stage 4: the trained policy on its own training frames, without the simulator.

Teacher forcing gives the action-token accuracy (as in training) and, on each episode's first frame, the
probability of its least likely target token (the decision margin: the arm starts at the same pose in
every layout, so only the objects tell those frames apart, and under 0.5 another token may win) with the
text before it. Greedy generation from the prompt alone, in batches as `lerobot-eval` batches its envs,
gives the share of frames acted exactly, the first frame of each episode that is not, and how often the
generated text parses completely.
"""

from __future__ import annotations

import json
from typing import Any

import torch

from lerobot_emma.policy.processor_emma import ACTION_MASK, INPUT_IDS, PROMPT_LENGTH
from lerobot_emma.reasoning.cot import ACTION_DIM
from lerobot_emma.study.common import REPO_ID, Study, slug
from lerobot_emma.utils.progress import progress


def open_loop(study: Study, variant: str) -> dict:
    """The variant's open-loop numbers, cached under `<out>/open_loop/`."""
    cached = study.run_dir / "open_loop" / f"{slug(variant)}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_emma.policy.modeling_emma import EmmaPolicy

    checkpoint = study.checkpoint(variant)
    policy = EmmaPolicy.from_pretrained(checkpoint).eval()
    if study.args.max_new_tokens:  # the evaluation's generation budget
        policy.config.max_new_tokens = study.args.max_new_tokens
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    meta = LeRobotDataset(REPO_ID, root=study.demos).meta
    delta = resolve_delta_timestamps(policy.config, meta)
    dataset = LeRobotDataset(REPO_ID, root=study.demos, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(dataset, batch_size=32, collate_fn=lerobot_collate_fn)
    correct = total = 0.0
    weakest = {}  # episode -> the probability of its first frame's least likely target token
    weakest_token = {}  # episode -> [the text before that token, the token]
    with torch.no_grad():
        for batch in progress(loader, desc=f"open loop {variant}", unit="batch"):
            processed = pre(batch)
            token_loss, stats = policy.forward(processed, reduction="token")  # [B, L - 1]
            n_action = int(processed[ACTION_MASK].sum())
            correct += stats["action_accuracy"] * n_action
            total += n_action
            # the answer's tokens only (ECoT's label mask also trains its prompt)
            answer = torch.arange(1, token_loss.shape[1] + 1)[None] >= processed[PROMPT_LENGTH][:, None]
            worst = token_loss.masked_fill(~answer, 0.0).max(1)
            for row in (batch["frame_index"] == 0).nonzero().flatten().tolist():
                episode, position = int(batch["episode_index"][row]), int(worst.indices[row])
                weakest[episode] = float(torch.exp(-worst.values[row]))
                weakest_token[episode] = token_in_context(
                    policy.tokenizer, processed[INPUT_IDS][row, 1:], position
                )
        result = {
            "action_accuracy": correct / total,
            "first_frame_p": weakest,
            "first_frame_token": weakest_token,
            **greedy(policy, pre, dataset, study.args.eval_batch_size),
        }
    cached.parent.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(result))
    return result


def greedy(policy, pre, dataset, batch_size: int) -> dict:
    """Greedy generation on every training frame from its prompt alone (the frame's targets are cut
    off), as the policy acts in closed loop: the share of frames whose action is the demonstration's
    (every bin), the first frame of each episode where it is not (None: none), and for the reasoning
    formats how often the generated text parsed completely. A policy that reproduces every frame of a
    demonstration reproduces the demonstration in the (deterministic) simulator."""
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_emma.reasoning.gripper_conventions import transform_gripper

    tokens = policy.action_tokenizer
    exact, parsed, first_miss = 0, 0, {}
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, collate_fn=lerobot_collate_fn)
    for raw in progress(loader, desc="greedy", unit="batch"):
        batch = pre(raw)
        policy.reset()
        actions = policy.select_action(batch).cpu()  # [B, 7]
        for row, action in enumerate(actions):
            label_ids = batch[INPUT_IDS][row][batch[ACTION_MASK][row]][:ACTION_DIM]
            wanted = transform_gripper(tokens.decode(label_ids), policy.config.gripper_transform)
            hit = bool(torch.allclose(action, wanted.float(), atol=1e-4))
            exact += hit
            parsed += policy.last_reasoning[row].complete
            episode, frame = int(raw["episode_index"][row]), int(raw["frame_index"][row])
            first_miss.setdefault(episode, None)
            if not hit and first_miss[episode] is None:
                first_miss[episode] = frame
    reasoning = policy.config.cot_format != "openvla"
    return {
        "greedy_exact": exact / len(dataset),
        "first_miss": first_miss,
        "parse_rate": parsed / len(dataset) if reasoning else None,
    }


def token_in_context(tokenizer: Any, targets: torch.Tensor, position: int, before: int = 6) -> list[str]:
    """[the `before` tokens' text before `targets[position]`, that token's text]: which decision a weak
    token is (a digit of NEXT GRIPPER, a direction word, an action bin) without the whole sequence."""
    context = tokenizer.decode(targets[max(0, position - before) : position].tolist())
    return [context, tokenizer.decode([int(targets[position])])]
