"""The Hub model card of an Emma policy, rendered offline (`push_model_to_hub` only adds the upload)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from huggingface_hub import ModelCard
from lerobot.configs.default import DatasetConfig, PeftConfig
from lerobot.configs.train import TrainPipelineConfig
from policy_fixtures import tiny_config

from lerobot_emma.policy.model_card import EMMA_X_PAPER, OPENVLA_PAPER, build_model_card

DATASET = "someone/bridge_emma"


def row(card: ModelCard, setting: str) -> str:
    """The value cell of one row of the Emma-X settings table."""
    (line,) = [line for line in card.text.splitlines() if line.startswith(f"| {setting} |")]
    return line.removeprefix(f"| {setting} |").removesuffix("|").strip()


def test_the_card_states_the_emma_settings(make_tiny, emma_dataset):
    features = make_tiny()[0].config  # input/output features as training sets them
    config = dataclasses.replace(
        features,
        backbone="declare-lab/Emma-X",
        without_motion_plan=True,
        reasoning_refresh="until_segment_end",
        reasoning_refresh_steps=3,
        segment_end_threshold_px=12.0,
        reuse_scope="all_reasoning",
        chunk_size=4,
        execute_action_chunk=True,
        lora_rank=32,
        dtype="bfloat16",
    )
    card = build_model_card(config, DATASET, None, ["widowx"], dataset_meta=emma_dataset.meta)

    assert row(card, "Backbone") == "[declare-lab/Emma-X](https://huggingface.co/declare-lab/Emma-X)"
    assert row(card, "Training dataset") == f"[{DATASET}](https://huggingface.co/datasets/{DATASET})"
    assert row(card, "Chain-of-thought format").startswith("`emma_x`: REASONING, SUBTASK, NEXT GRIPPER")
    assert row(card, "Ablations") == "`without_motion_plan` (no MOVEMENT block)"
    assert row(card, "Reasoning refresh").startswith("`until_segment_end`")
    assert "within 12 px" in row(card, "Reasoning refresh") and "after 3 steps" in row(
        card, "Reasoning refresh"
    )
    assert row(card, "Action chunk") == (
        "trained on 4 POLICIES groups per step; every group executed, one per control step"
    )
    assert row(card, "Reasoning refresh").endswith("only the action ids regenerated in between")
    assert row(card, "LoRA").startswith("internal LoRA: r=32, alpha=16, dropout=0, targets `llm`")
    assert row(card, "Parameter dtype") == "`bfloat16`"
    assert EMMA_X_PAPER in card.text and OPENVLA_PAPER in card.text
    assert "policy trained with [LeRobot]" not in card.text  # LeRobot's generic intro was replaced
    # LeRobot's own sections are kept, filled from the config and the dataset.
    assert "| `observation.images.image_0` | VISUAL |" in card.text
    assert f"- **Episodes:** {emma_dataset.meta.total_episodes}" in card.text
    assert "--policy.type=emma" in card.text  # not --policy.path=<backbone>: that is no LeRobot checkpoint
    assert card.data.base_model == "declare-lab/Emma-X" and card.data.datasets == DATASET
    assert {"emma-x", "openvla", "lerobot", "widowx"} <= set(card.data.tags)


def test_a_peft_card_names_the_adapters_and_their_base(llama2_tokenizer_model):
    config = tiny_config(llama2_tokenizer_model, use_peft=True, cot_format="openvla")
    config.pretrained_path = Path("outputs/bases/tiny")
    train = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/bridge_sample_emma"),
        policy=config,
        peft=PeftConfig(r=8),
        steps=20,
        batch_size=4,
    )
    card = build_model_card(config, train.dataset.repo_id, "apache-2.0", None, cfg=train)

    lora = row(card, "LoRA")
    assert lora.startswith("PEFT adapters (`--peft`): LORA, r=8, alpha=peft's default, targets `llm`")
    assert "on top of the base policy `outputs/bases/tiny`" in lora
    assert row(card, "Backbone").startswith("`tiny` (a small random model")
    assert row(card, "Training dataset") == "`local/bridge_sample_emma`"  # a local dataset: no Hub link
    assert row(card, "Chain-of-thought format").startswith("`openvla`: none")
    assert row(card, "Ablations") == "none (the full chain of thought)"
    assert row(card, "Reasoning refresh").startswith("`every_step`")
    assert row(card, "Action chunk") == "trained on 1 POLICIES group per step; the first executed"
    assert "| Training steps | 20 |" in card.text
    assert card.data.base_model is None


def test_generate_model_card_validates_the_emma_card(make_tiny, monkeypatch):
    validated = []
    monkeypatch.setattr(ModelCard, "validate", lambda card, *args, **kwargs: validated.append(card))
    policy = make_tiny()[0]
    card = policy.generate_model_card(DATASET, "emma", None, None)
    assert validated == [card]
    assert row(card, "LoRA") == "none: full fine-tuning"
