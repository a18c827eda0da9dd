"""The Hub model card of an Emma policy: LeRobot's card, whose generic intro becomes an Emma-X section.

The section states what a reader needs to reuse the checkpoint and that `config.json` alone does not
explain: the backbone, the training dataset, the chain-of-thought format and its ablations, how often
the reasoning is regenerated, and the LoRA setup (internal, `--peft` adapters on a base, or none). The
rest (inputs and outputs, dataset, training settings, commands) is LeRobot's own template.
"""

from __future__ import annotations

import dataclasses
from importlib.resources import files
from pathlib import Path
from typing import Any

from huggingface_hub import ModelCard, ModelCardData
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.pretrained import _build_card_context

from lerobot_emma.model.loading import REPO_ID
from lerobot_emma.policy.configuration_emma import TINY_BACKBONE, EmmaConfig

EMMA_X_PAPER = "https://arxiv.org/abs/2412.11974"
OPENVLA_PAPER = "https://arxiv.org/abs/2406.09246"
ECOT_PAPER = "https://arxiv.org/abs/2407.08693"
CARD_TAGS = {"robotics", "lerobot", "emma", "emma-x", "openvla", "vision-language-action", "chain-of-thought"}
# LeRobot's intro for a policy type it does not know; the Emma section takes its place.
GENERIC_INTRO = (
    "This is a **{{ model_name }}** policy trained with [LeRobot](https://github.com/huggingface/lerobot)."
)
COT_FORMATS = {
    "emma_x": "REASONING, SUBTASK, NEXT GRIPPER, MOVEMENT and POLICIES blocks (Emma-X)",
    "ecot": f"ECoT tags, TASK ... ACTION ([ECoT]({ECOT_PAPER}))",
    "openvla": "none: action tokens only (the OpenVLA baseline)",
}
ABLATIONS = {
    "without_motion_plan": "no MOVEMENT block",
    "without_lookahead_gripper": "no NEXT GRIPPER block",
    "without_grounded_reasoning": "no REASONING and SUBTASK blocks",
}
LORA_TARGETS = {
    "llm": "the Llama decoder's linear layers; vision backbone and projector frozen",
    "all_linear": "OpenVLA's all-linear: ViT blocks, projector and Llama linear layers",
}


def is_hub_id(name: str) -> bool:
    return name != TINY_BACKBONE and not Path(name).expanduser().exists() and bool(REPO_ID.match(name))


def _link(name: str, kind: str = "") -> str:
    """A Hub link for a repo id, the bare name in code style otherwise (local folders, `local/...`)."""
    if is_hub_id(name) and not name.startswith("local/"):
        return f"[{name}](https://huggingface.co/{kind}{name})"
    return f"`{name}`"


def _backbone(config: EmmaConfig) -> str:
    if config.backbone == TINY_BACKBONE:
        return "`tiny` (a small random model for tests and demos, not a trained backbone)"
    return _link(config.backbone)


def _ablations(config: EmmaConfig) -> str:
    on = [f"`{name}` ({what})" for name, what in ABLATIONS.items() if getattr(config, name)]
    return ", ".join(on) or "none (the full chain of thought)"


def _refresh(config: EmmaConfig) -> str:
    n = config.reasoning_refresh_steps
    between = {"high_level": "MOVEMENT + POLICIES", "all_reasoning": "only the action ids"}[
        config.reuse_scope
    ]
    return {
        "every_step": "`every_step`: the full reasoning at every control step",
        "every_n_steps": f"`every_n_steps`: the full reasoning every {n} steps, {between} regenerated in "
        "between",
        "until_segment_end": "`until_segment_end`: the full reasoning when the gripper comes within "
        f"{config.segment_end_threshold_px:g} px of the predicted look-ahead pixel, or after {n} steps; "
        f"{between} regenerated in between",
    }[config.reasoning_refresh]


def _chunk(config: EmmaConfig) -> str:
    trained = f"trained on {config.chunk_size} POLICIES group{'s' if config.chunk_size > 1 else ''} per step"
    run = (
        "every group executed, one per control step" if config.execute_action_chunk else "the first executed"
    )
    return f"{trained}; {run}"


def _lora(config: EmmaConfig, peft: dict[str, Any] | None) -> str:
    if config.lora_rank:
        return (
            f"internal LoRA: r={config.lora_rank}, alpha={config.lora_alpha}, "
            f"dropout={config.lora_dropout:g}, targets `{config.lora_targets}` "
            f"({LORA_TARGETS[config.lora_targets]}). The checkpoint holds the adapters only; loading "
            "rebuilds the frozen base from the backbone"
        )
    if peft is None and not config.use_peft:
        return "none: full fine-tuning"
    peft = peft or {}
    alpha = peft.get("lora_alpha") or "peft's default"
    targets = peft.get("target_modules") or f"`{config.lora_targets}` ({LORA_TARGETS[config.lora_targets]})"
    base = f" on top of the base policy `{config.pretrained_path}`" if config.pretrained_path else ""
    return (
        f"PEFT adapters (`--peft`): {peft.get('method_type', 'LORA')}, r={peft.get('r', '?')}, "
        f"alpha={alpha}, targets {targets}{base}; `adapter_config.json` names the base to load them on"
    )


def emma_section(config: EmmaConfig, dataset_repo_id: str | None, peft: dict[str, Any] | None) -> str:
    """The Markdown that replaces LeRobot's generic intro: what Emma-X is, and this policy's settings."""
    rows = {
        "Backbone": _backbone(config),
        "Training dataset": _link(dataset_repo_id, "datasets/") if dataset_repo_id else "not recorded",
        "Chain-of-thought format": f"`{config.cot_format}`: {COT_FORMATS[config.cot_format]}",
        "Ablations": _ablations(config),
        "Gripper pixel in the prompt": f"`{config.gripper_source}`",
        "Reasoning refresh": _refresh(config),
        "Action chunk": _chunk(config),
        "LoRA": _lora(config, peft),
        "Parameter dtype": f"`{config.dtype}`",
    }
    table = "\n".join(f"| {name} | {value} |" for name, value in rows.items())
    return (
        f"An [Emma-X]({EMMA_X_PAPER}) policy (Sun, Hong et al., ACL 2025): a vision-language-action model "
        f"on [OpenVLA]({OPENVLA_PAPER})'s architecture that writes a grounded chain of thought (the "
        "subtask and why, the look-ahead 2-D gripper position, the 3-D motion plan to it) before its 7-D "
        "action tokens. Built with the `lerobot_emma` plugin (`--policy.type=emma`) for "
        "[LeRobot](https://github.com/huggingface/lerobot).\n\n"
        "## Emma-X settings\n\n| Setting | Value |\n| --- | --- |\n"
        f"{table}\n"
    )


def _peft_settings(cfg: TrainPipelineConfig | None) -> dict[str, Any] | None:
    peft = getattr(cfg, "peft", None)
    return dataclasses.asdict(peft) if peft is not None else None


def _template() -> str:
    template = files("lerobot.templates").joinpath("lerobot_modelcard_template.md").read_text("utf-8")
    if GENERIC_INTRO in template:
        return template.replace(GENERIC_INTRO, "{{ emma_section }}")
    return template + "\n{{ emma_section }}\n"


def build_model_card(
    config: EmmaConfig,
    dataset_repo_id: str | None,
    license: str | None,
    tags: list[str] | None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: Any | None = None,
) -> ModelCard:
    """The card `push_model_to_hub` uploads, built offline (LeRobot's `generate_model_card` also validates
    it against the Hub)."""
    dataset_repo_id = dataset_repo_id or getattr(dataset_meta, "repo_id", None)
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | CARD_TAGS),
        model_name=config.type,
        datasets=dataset_repo_id,
        base_model=config.backbone if is_hub_id(config.backbone) else None,
    )
    context = _build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    # `base_model` stays out of the template: it would suggest `--policy.path=<backbone>`, which is not a
    # LeRobot checkpoint (the section names the backbone instead).
    context["policy_repo_id"] = config.repo_id
    context["emma_section"] = emma_section(config, dataset_repo_id, _peft_settings(cfg))
    return ModelCard.from_template(card_data, template_str=_template(), **context)
