"""The Emma policy: an OpenVLA backbone that writes its chain of thought, then 7 action tokens.

Training: cross-entropy on the target tokens that `processor_emma.EmmaPackInputsStep` appended to the
prompt (reasoning + action ids + EOS); the action-token part and the reasoning part are reported apart.

Inference (`select_action`): each row's step is planned by the `reasoning_refresh` mode (`refresh.py`,
one class per mode): a full greedy generation of the reasoning and actions, or a continuation after the
reasoning kept from an earlier step, or (`background`) the action ids after the latest complete reasoning
while the next one is generated in the same forward passes. When an output has no readable action group
(an untrained model writes anything), the actions are decoded again, restricted to the 256 action ids,
after the forced prefix `POLICIES:\\n` (Emma-X) / `ACTION: ` (ECoT) that follows the prompt. The control
loop therefore always gets a (B, 7) normalised action in [-1, 1], whatever the model writes. With
`execute_action_chunk` the later groups of the POLICIES block are queued per row and executed on the
following calls before anything is generated again.

Checkpoints (`_save_pretrained` / `from_pretrained`): `model.safetensors` carries, in its metadata, what it
holds and the backbone's architecture. A full checkpoint is loaded into a backbone built empty (meta
device) from that architecture, so the backbone's own weights are never read and then overwritten. With
internal LoRA (`lora_rank > 0`) only the trainable tensors are written; loading rebuilds the frozen base
from `config.backbone` (for `tiny` a seeded random model, checked against a digest) and puts them on top.
`--peft` adapters are saved by peft itself, on top of an `emma-export-base` checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from huggingface_hub import ModelCard
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.device_utils import resolve_safetensors_device
from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.tuners_utils import cast_adapter_dtype
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from lerobot_emma import schema
from lerobot_emma.model.configuration import OpenVLAConfig
from lerobot_emma.model.head_loss import HeadLoss, linear_cross_entropy
from lerobot_emma.model.modeling import IGNORE_INDEX, OpenVLAModel
from lerobot_emma.policy.configuration_emma import TINY_BACKBONE, EmmaConfig
from lerobot_emma.policy.cpu_memory import keep_freed_memory
from lerobot_emma.policy.model_card import build_model_card
from lerobot_emma.policy.processor_emma import (
    ACTION_MASK,
    ATTENTION_MASK,
    INPUT_IDS,
    LABELS,
    PIXEL_VALUES,
    PROMPT_LENGTH,
    REUSED_LENGTH,
    backbone_config,
    cached_tokenizer,
    pixel_on_grid,
)
from lerobot_emma.policy.refresh import Reasoner, RowState, refresh_mode
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import ParsedReasoning
from lerobot_emma.reasoning.gripper_conventions import transform_gripper

TINY_SEED = 0  # seed of the tiny backbone's private RNG
# The Llama decoder's linear layers (only the LLM has modules of these names).
LLM_LINEAR = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
# `model.safetensors` metadata: what the file holds, the backbone's architecture, the rebuilt tiny base.
CONTENTS_KEY, FULL, TRAINABLE = "emma.contents", "full", "trainable"
BACKBONE_KEY = "emma.backbone_config"
FROZEN_SHA256_KEY = "emma.frozen_sha256"
MODEL_PREFIX = "model."  # the backbone's tensors in the policy's state dict
REDUCTIONS = ("mean", "none", "token")  # forward: the batch mean, one loss per sample, one per target token
logger = logging.getLogger(__name__)


def build_backbone(config: EmmaConfig) -> OpenVLAModel:
    """`tiny` -> random `tiny_config()` model (`tiny_layers` deep); else `OpenVLAModel.from_pretrained`.

    The tiny weights come from a private RNG seeded with `TINY_SEED`: every build gives the same model
    (so a LoRA checkpoint of a tiny policy can rebuild its frozen base), and the global RNG is untouched.
    """
    dtype = getattr(torch, config.dtype)
    if config.backbone == TINY_BACKBONE:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(TINY_SEED)
            return OpenVLAModel.from_config(backbone_config(config), dtype=dtype)
    return OpenVLAModel.from_pretrained(config.backbone, dtype=dtype)


def lora_target_modules(model: OpenVLAModel, targets: str) -> list[str]:
    """peft `target_modules` for `EmmaConfig.lora_targets`.

    peft matches list entries as name suffixes, so they hold on the backbone (internal LoRA) and inside
    the policy (`--peft`, where it sits under `model.`). peft's own `all-linear` does not fit this model:
    it spares the LM head only of transformers models, and it would adapt the ViT modules the forward
    never reads, whose adapters get no gradient (DDP fails on them).
    """
    if targets == "llm":
        return list(LLM_LINEAR)
    unused = {id(p) for _, p in model.vision_backbone.unused_parameters()}
    head = model.language_model.get_output_embeddings()
    return [
        name
        for name, module in model.named_modules()
        if isinstance(module, nn.Linear) and module is not head and id(module.weight) not in unused
    ]


def weights_sha256(tensors: dict[str, Tensor]) -> str:
    """Digest of the names and bytes of `tensors`: checks that a rebuilt frozen base is the saved one's."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        digest.update(name.encode())
        digest.update(tensors[name].detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


class EmmaPolicy(PreTrainedPolicy):
    """Emma-X / ECoT / OpenVLA-style policy over `OpenVLAModel` (see the module docstring)."""

    config_class = EmmaConfig
    name = "emma"

    def __init__(
        self,
        config: EmmaConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        *,
        defer_backbone: bool = False,
        **kwargs: Any,
    ) -> None:
        """`defer_backbone` (set by `from_pretrained`): leave the backbone to `_load_as_safetensor`, which
        builds it once the checkpoint says what it holds."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.last_reasoning: list[ParsedReasoning] = []
        self.last_gripper_px: list[tuple[int, int] | None] = []  # the prompts' current pixel (224 grid)
        self.last_refreshed: list[bool] = []  # whether the last step's reasoning was generated on its frame
        self.last_staleness: list[int | None] = []  # how many steps old it was (None: no reasoning)
        self._rows: list[RowState] = []  # per batch row: kept reasoning, staleness, queue, pending answer
        if config.keep_freed_memory and config.device == "cpu":
            keep_freed_memory()
        if not defer_backbone:
            self._set_backbone(build_backbone(config))

    def _set_backbone(self, model: OpenVLAModel) -> None:
        """Install the backbone; with `lora_rank > 0` put the LoRA adapters on it, freezing the rest.

        The adapters are float32 on a bfloat16 base, as `get_peft_model` (and so `--peft`) makes them:
        bfloat16 weights would lose AdamW's small updates.
        """
        if self.config.lora_rank:
            inject_adapter_in_model(self._lora_config(model), model)
            cast_adapter_dtype(model, adapter_name="default")
        model.set_gradient_checkpointing(self.config.gradient_checkpointing)
        self.model = model
        self.action_tokenizer = ActionTokenizer(vocab_size=model.vocab_size, n_bins=self.config.n_action_bins)

    def _lora_config(self, model: OpenVLAModel) -> LoraConfig:
        """The internal LoRA (OpenVLA's recipe: gaussian init, B = 0, so training starts at the base)."""
        return LoraConfig(
            r=self.config.lora_rank,
            lora_alpha=self.config.lora_alpha,
            lora_dropout=self.config.lora_dropout,
            target_modules=lora_target_modules(model, self.config.lora_targets),
            init_lora_weights="gaussian",
        )

    @property
    def tokenizer(self) -> Any:
        return cached_tokenizer(self.config.resolved_tokenizer_path())

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Start of an episode: forget every row's cached and pending reasoning, queued actions and last
        reasoning."""
        self.last_reasoning = []
        self.last_gripper_px = []
        self.last_refreshed = []
        self.last_staleness = []
        self._rows = []

    def bind_rows(self, rows: list[RowState]) -> None:
        """The next step's batch rows carry these states, one per row, kept by the caller between steps.

        For a server batching several clients (`lerobot_emma.serve`): each client keeps its own reasoning,
        queue and staleness however the batches are made up; a new `RowState()` starts its episode.
        """
        self._rows = rows
        self.last_reasoning = [ParsedReasoning() for _ in rows]

    @property
    def last_info(self) -> dict[str, list[Any]]:
        """The last step per row as plain values, for an env's `info`, a log line or JSON: the parsed
        reasoning, whether it was generated on this step's frame, how many steps old it is (`staleness`),
        how many background answers were dropped unparsed, and the current gripper pixel of the prompt."""
        return {
            "reasoning": [asdict(parsed) for parsed in self.last_reasoning],
            "refreshed": list(self.last_refreshed),
            "staleness": list(self.last_staleness),
            "dropped_reasoning": [row.dropped for row in self._rows],
            "gripper_px": list(self.last_gripper_px),
        }

    # --- checkpoints and the Hub ------------------------------------------------------------------------

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any) -> EmmaPolicy:
        """LeRobot's loader; the backbone is built from what `model.safetensors` holds (module docstring)."""
        return super().from_pretrained(pretrained_name_or_path, defer_backbone=True, **kwargs)

    @classmethod
    def _load_as_safetensor(
        cls, model: EmmaPolicy, model_file: str, map_location: str, strict: bool
    ) -> EmmaPolicy:
        with safe_open(model_file, framework="pt") as handle:
            metadata = handle.metadata() or {}
        if metadata.get(CONTENTS_KEY, FULL) == FULL:  # files written before the key existed are full
            device = resolve_safetensors_device(map_location)
            model._load_full(load_file(model_file, device=device), metadata, device, strict)
        else:
            model._load_trainable(load_file(model_file), metadata)
        return model

    def _load_full(
        self, state: dict[str, Tensor], metadata: dict[str, str], device: str, strict: bool
    ) -> None:
        """Every tensor is in `state`: build the backbone empty and take them (no copy, no double load)."""
        if self.config.lora_rank:
            raise ValueError(
                f"lora_rank={self.config.lora_rank}, but this checkpoint holds a whole policy: internal LoRA "
                "rebuilds its frozen base from `backbone`. For adapters on a policy checkpoint use --peft.r"
            )
        if BACKBONE_KEY in metadata:
            architecture = OpenVLAConfig.from_dict(json.loads(metadata[BACKBONE_KEY]))
        else:
            architecture = backbone_config(self.config)
        dtype = getattr(torch, self.config.dtype)
        model = OpenVLAModel.from_config(architecture, device="meta", dtype=dtype)
        weights = {
            k.removeprefix(MODEL_PREFIX): v.to(dtype) if v.is_floating_point() else v
            for k, v in state.items()
            if k.startswith(MODEL_PREFIX)
        }
        expected = model.state_dict().keys()
        missing = sorted(expected - weights.keys())
        unexpected = sorted(k for k in state if k.removeprefix(MODEL_PREFIX) not in expected)
        if missing or (strict and unexpected):
            raise ValueError(
                f"checkpoint does not fit its backbone ({architecture.vision_backbone_id}, "
                f"{architecture.llm_backbone_id}): {len(missing)} missing tensors {missing[:5]}, "
                f"{len(unexpected)} unexpected {unexpected[:5]}"
            )
        if unexpected:
            logger.warning("ignoring %d unexpected checkpoint tensors: %s", len(unexpected), unexpected[:5])
        model.assign_weights({k: weights[k] for k in expected}, device)
        self._set_backbone(model)

    def _load_trainable(self, state: dict[str, Tensor], metadata: dict[str, str]) -> None:
        """Only the trainable tensors are in `state`: rebuild the frozen base, check it, load them on top."""
        self._set_backbone(build_backbone(self.config))
        own = self.state_dict()
        trainable = {name for name, p in self.named_parameters() if p.requires_grad}
        missing, unexpected = sorted(trainable - state.keys()), sorted(state.keys() - own.keys())
        if missing or unexpected:
            raise ValueError(
                "this checkpoint holds only the trainable tensors of an internal-LoRA policy and they do not "
                f"fit lora_rank={self.config.lora_rank}, lora_targets={self.config.lora_targets!r}: "
                f"{len(missing)} missing {missing[:5]}, {len(unexpected)} unexpected {unexpected[:5]}; "
                "load it with the config.json saved next to it"
            )
        saved_digest = metadata.get(FROZEN_SHA256_KEY)
        if saved_digest and weights_sha256({k: v for k, v in own.items() if k not in state}) != saved_digest:
            raise ValueError(
                "the rebuilt tiny backbone differs from the one these adapters were trained on (another "
                "torch, timm or transformers version initialises it differently); train again"
            )
        self.load_state_dict(state, strict=False)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """`config.json` + `model.safetensors`: every tensor, or with internal LoRA only the trainable ones
        (plus, for `tiny`, the digest of the frozen rest); the metadata records which, and the backbone's
        architecture."""
        self.config._save_pretrained(save_directory)
        tensors = self.state_dict() if state_dict is None else state_dict
        metadata = {"format": "pt", CONTENTS_KEY: FULL, BACKBONE_KEY: json.dumps(self.model.config.to_dict())}
        if self.config.lora_rank:
            trainable = {name for name, p in self.named_parameters() if p.requires_grad}
            if self.config.backbone == TINY_BACKBONE:
                metadata[FROZEN_SHA256_KEY] = weights_sha256(
                    {k: v for k, v in tensors.items() if k not in trainable}
                )
            tensors = {k: v for k, v in tensors.items() if k in trainable}
            metadata[CONTENTS_KEY] = TRAINABLE
        tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
        save_file(tensors, str(save_directory / SAFETENSORS_SINGLE_FILE), metadata=metadata)

    def _get_default_peft_targets(self) -> dict[str, Any]:
        """`--peft` without `--peft.target_modules` adapts the `lora_targets` layers (default: the LLM's)."""
        return {"target_modules": lora_target_modules(self.model, self.config.lora_targets)}

    def _validate_peft_config(self, peft_config: Any) -> None:
        super()._validate_peft_config(peft_config)
        if self.config.lora_rank:
            raise ValueError(
                f"this policy already has internal LoRA adapters (lora_rank={self.config.lora_rank}); "
                "--peft puts its own on a policy checkpoint: use one or the other"
            )
        targets = getattr(peft_config, "target_modules", None)
        if isinstance(targets, str) and targets.lower() == "all-linear":
            raise ValueError(
                "--peft.target_modules=all-linear would also adapt Emma's LM head and the ViT modules the "
                "forward never reads; leave it unset for the LLM's linear layers, or add "
                "--policy.lora_targets=all_linear for OpenVLA's all-linear recipe"
            )

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: TrainPipelineConfig | None = None,
        dataset_meta: Any | None = None,
    ) -> ModelCard:
        """LeRobot's card with an Emma-X section (`model_card.build_model_card`), validated as LeRobot does
        (a Hub request: `push_model_to_hub` is online anyway)."""
        card = build_model_card(self.config, dataset_repo_id, license, tags, cfg, dataset_meta)
        card.validate()
        return card

    # --- training ---------------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict[str, Any]]:
        """Token cross-entropy on the targets (each token weighted by `focal_gamma`, if set), averaged per
        sample; `reduction="none"` gives one loss per sample, `"token"` the plain cross-entropy of each
        target token ([B, L - 1], aligned with `labels[:, 1:]`, 0 where nothing is supervised).

        The LM head is evaluated at the supervised positions only, by a loss that keeps nothing of its
        [N, V] logits but their softmax (`_head_loss`, `model.head_loss`): the same loss, statistics and
        gradients as the full [B, L + 256, V] logits up to float rounding, at a fraction of the cost.
        """
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        if self.training and self.config.stale_reasoning_on and REUSED_LENGTH not in batch:
            raise ValueError(
                "stale_reasoning_prob is set but the batch's preprocessor applies none: it reads the "
                "training dataset's frames, which LeRobot hands to a preprocessor built for "
                "--policy.type=emma, not to one loaded from a checkpoint (--policy.path, emma-export-base "
                "folders included). Train with --policy.type=emma --policy.backbone=... (internal LoRA: "
                "--policy.lora_rank)."
            )
        labels, action_mask = batch[LABELS], batch[ACTION_MASK]
        # Layout [BOS, P patches, text 1..L-1]: text token t + 1 is predicted at position P + t, and
        # token 1 from the last patch, so positions P .. P + L - 2 predict labels[:, 1:].
        targets, is_action = labels[:, 1:], action_mask[:, 1:]
        trained = targets != IGNORE_INDEX  # [B, L - 1]
        selected = F.pad(trained, (self.model.num_patches, 1))  # [B, P + L]
        input_ids = (
            self._noisy_action_inputs(batch[INPUT_IDS], action_mask) if self.training else batch[INPUT_IDS]
        )
        pixels, attention = batch[PIXEL_VALUES], batch[ATTENTION_MASK]
        hidden = self.model.hidden_states(input_ids, pixels, attention)  # [B, P + L, H]
        flat_targets, flat_is_action = targets[trained], is_action[trained]  # [N]
        scores = self._head_loss(hidden, selected, flat_targets, flat_is_action)
        token_loss = torch.zeros(targets.shape, dtype=scores.loss.dtype, device=scores.loss.device)
        token_loss = token_loss.masked_scatter(trained, scores.loss)  # [B, L - 1], 0 where untrained
        stats = self._split_stats(scores, flat_targets, flat_is_action, _in_prompt(batch, targets)[trained])
        if reduction == "token":
            return token_loss, stats
        if self.config.focal_gamma:  # (1 - p) ** gamma, p = exp(-loss), a constant for the gradient
            token_loss = token_loss * (-torch.expm1(-token_loss.detach())).pow(self.config.focal_gamma)
        per_sample = token_loss.sum(1) / trained.sum(1).clamp(min=1)
        return (per_sample if reduction == "none" else per_sample.mean()), stats

    def _head_loss(self, hidden: Tensor, selected: Tensor, targets: Tensor, is_action: Tensor) -> HeadLoss:
        """The head's float32 token losses at the `selected` [B, P + L] positions of `hidden`, whether each
        target is the top logit, and the predicted ids of the action rows."""
        head = self.model.language_model.get_output_embeddings()
        if type(head) is not nn.Linear or head.bias is not None:
            raise TypeError(
                f"the training loss needs the LM head as a bias-free nn.Linear, got {type(head).__name__}: "
                "adapters on the LM head are not supported (leave it out of the LoRA/peft targets)"
            )
        return linear_cross_entropy(hidden[selected], head.weight, targets, is_action)

    def _noisy_action_inputs(self, input_ids: Tensor, action_mask: Tensor) -> Tensor:
        """`action_input_noise_bins`: a share of the action ids fed to the model moved by 1..k bins (kept
        inside the action ids); the labels are the clean ids."""
        k, share = self.config.action_input_noise_bins, self.config.action_input_noise_prob
        if not k or not share:
            return input_ids
        magnitude = torch.randint(1, k + 1, input_ids.shape, device=input_ids.device)
        sign = torch.randint(0, 2, input_ids.shape, device=input_ids.device) * 2 - 1
        hit = action_mask & (torch.rand(input_ids.shape, device=input_ids.device) < share)
        first, last = self.action_tokenizer.first_id, self.action_tokenizer.last_id
        return torch.where(hit, (input_ids + sign * magnitude).clamp(first, last), input_ids)

    def _split_stats(self, scores: HeadLoss, targets: Tensor, is_action: Tensor, in_prompt: Tensor) -> dict:
        """Action-token loss/accuracy, the L1 of the decoded actions, and the reasoning (CoT) part, for
        logging, over the N supervised tokens; where the prompt is in the loss (ECoT's label mask), its
        tokens are reported apart (`prompt_loss`, `prompt_accuracy`), not as reasoning. The L1 is in the
        normalised [-1, 1] space, predicted ids decoded as the reference does (a non-action id counts as an
        end bin). A token counts as correct when its target has the highest logit (greedy decoding's pick
        but for exact ties)."""
        cot = ~is_action & ~in_prompt
        with torch.no_grad():
            token_loss, correct = scores.loss.detach(), scores.correct.float()
            decode = self.action_tokenizer.decode
            l1 = (decode(scores.predicted, strict=False) - decode(targets[is_action], strict=False)).abs()
            stats = {
                "action_loss": _masked_mean(token_loss, is_action),
                "cot_loss": _masked_mean(token_loss, cot),
                "action_l1": float(l1.mean()) if l1.numel() else float("nan"),
                "action_accuracy": _masked_mean(correct, is_action),
                "cot_accuracy": _masked_mean(correct, cot),
                "n_target_tokens": float(targets.numel()),
            }
            if in_prompt.any():
                stats["prompt_loss"] = _masked_mean(token_loss, in_prompt)
                stats["prompt_accuracy"] = _masked_mean(correct, in_prompt)
            return stats

    # --- inference --------------------------------------------------------------------------------------

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> Tensor:
        """(B, 7) normalised action for this step: a queued group (`execute_action_chunk`), else the first
        group of this step's plan."""
        if not self.config.execute_action_chunk:
            return self.predict_action_chunk(batch)[:, 0]
        self._observe(batch)
        empty = [b for b, row in enumerate(self._rows) if not row.queue]
        for b, row in enumerate(self._rows):
            if row.queue:  # a queued group of the cached reasoning
                self.last_staleness[b] = row.age
        if empty:
            for b, groups in zip(empty, self._plan(batch, empty), strict=True):
                self._rows[b].queue = groups
        ids = torch.as_tensor([row.queue.pop(0) for row in self._rows])
        return self._decode(ids)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any]) -> Tensor:
        """(B, K, 7): this step's plan per row, refreshing or reusing its reasoning (`reasoning_refresh`).

        K = 1 unless `execute_action_chunk`; then K is the most valid POLICIES groups of any row, shorter
        rows repeated on their last group. Does not touch the `select_action` queue.
        """
        self._observe(batch)
        plans = self._plan(batch, list(range(len(self._rows))))
        k = max(len(groups) for groups in plans)
        ids = torch.as_tensor([groups + groups[-1:] * (k - len(groups)) for groups in plans])
        return self._decode(ids)

    def _observe(self, batch: dict[str, Any]) -> None:
        """A control step starts: each row's current gripper pixel; one state per row (a new batch size
        means new envs, so nothing is carried over)."""
        batch_size = len(batch[PROMPT_LENGTH])
        self.last_gripper_px = _current_pixels(batch, batch_size)
        self.last_refreshed = [False] * batch_size
        self.last_staleness = [None] * batch_size
        if len(self._rows) != batch_size:
            self._rows = [RowState() for _ in range(batch_size)]
            self.last_reasoning = [ParsedReasoning() for _ in range(batch_size)]
        for row in self._rows:
            row.tick()

    def _plan(self, batch: dict[str, Any], rows: list[int]) -> list[list[list[int]]]:
        """Per row of `rows`: the action-id groups to execute (>= 1; only the first unless chunking)."""
        prompts = [batch[INPUT_IDS][b][: int(batch[PROMPT_LENGTH][b])] for b in rows]
        reasoner = Reasoner(self.model, self.tokenizer, self.action_tokenizer, self.config)
        steps = refresh_mode(self.config).plan(
            reasoner,
            [self._rows[b] for b in rows],
            batch[PIXEL_VALUES][rows],
            prompts,
            [self.last_gripper_px[b] for b in rows],
        )
        for b, step in zip(rows, steps, strict=True):
            self.last_reasoning[b], self.last_refreshed[b] = step.parsed, step.refreshed
            self.last_staleness[b] = step.staleness
            logger.debug("emma reasoning[%d] (refreshed=%s): %s", b, step.refreshed, step.parsed)
        return [step.groups for step in steps]

    def _decode(self, ids: Tensor) -> Tensor:
        """Action ids -> bin centres in [-1, 1], float32 on the model's device, the gripper then in the
        env's convention (`gripper_transform`; the postprocessor leaves the gripper as it is)."""
        values = transform_gripper(self.action_tokenizer.decode(ids.cpu()), self.config.gripper_transform)
        return values.to(self.model.device, torch.float32)


def _current_pixels(batch: dict[str, Any], batch_size: int) -> list[tuple[int, int] | None]:
    """Each row's current gripper pixel on the 224 grid, None when the observation has none (or NaN)."""
    column = batch.get(schema.GRIPPER_PX)
    if not isinstance(column, Tensor) or column.shape != (batch_size, 2):
        return [None] * batch_size
    return [pixel_on_grid(xy) for xy in column]


def _in_prompt(batch: dict[str, Any], targets: Tensor) -> Tensor:
    """[B, L - 1]: whether each of `labels[:, 1:]` is a prompt id (in the loss only under ECoT's mask)."""
    positions = torch.arange(1, targets.shape[1] + 1, device=targets.device)
    return positions[None] < batch[PROMPT_LENGTH].to(targets.device)[:, None]


def _masked_mean(values: Tensor, mask: Tensor) -> float:
    count = mask.sum()
    return float((values * mask).sum() / count) if count else float("nan")
