"""Pre/post-processors of the Emma policy: LeRobot's standard steps plus registered Emma steps.

Preprocessor: rename -> add batch dim -> `emma_stash_gripper` -> normalise -> `emma_clamp_action` ->
`emma_pack_inputs` -> device.
Postprocessor: `emma_stash_gripper` -> unnormalise -> `emma_gripper_passthrough` -> cpu; with
`action_statistics=checkpoint` (a released checkpoint run as released): `emma_unnormalize_norm_stats` -> cpu.

The standard steps keep their registry names (`rename_observations_processor`, `normalizer_processor`,
`unnormalizer_processor`, `device_processor`) because `lerobot-train` / `lerobot-eval` override them by
name. LeRobot's QUANTILES mode is OpenVLA's BOUNDS_Q99 without the clip and without the gripper mask
(OpenVLA leaves the gripper, 0 = close, 1 = open, raw). So `emma_stash_gripper` copies the gripper column
into the transition's complementary data, which the (un)normaliser passes through untouched, and the step
after it puts that raw value back: `emma_clamp_action` also clips the action to [-1, 1],
`emma_gripper_passthrough` returns the predicted gripper unchanged. The Emma steps hold no statistics, so
they stay right when `lerobot-train --policy.path` overrides only the (un)normaliser's. The steps on
actions are in `action_steps.py`; this module packs the inputs and assembles the pipelines.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import PolicyAction
from lerobot.processor import (
    EnvTransition,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from lerobot_emma import schema
from lerobot_emma.model.configuration import OpenVLAConfig, tiny_config
from lerobot_emma.model.eval_images import eval_image
from lerobot_emma.model.image_processing import preprocess_images, to_uint8_hwc
from lerobot_emma.model.loading import checkpoint_file
from lerobot_emma.model.modeling import IGNORE_INDEX
from lerobot_emma.model.tokenization import load_llama2_tokenizer
from lerobot_emma.policy.action_steps import (
    EmmaClampActionStep,
    EmmaGripperPassthroughStep,
    EmmaNormStatsUnnormalizeStep,
    EmmaStashGripperStep,
)
from lerobot_emma.policy.configuration_emma import TINY_BACKBONE, EmmaConfig
from lerobot_emma.policy.refresh import reasoning_prefix
from lerobot_emma.policy.stale_reasoning import (
    NO_REASONING,
    ReasoningHistory,
    StaleReasoning,
    age_ids,
)
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import (
    EMMA_GRID,
    Ablations,
    CotFields,
    ids_to_bins,
    parse_policy_bins,
    prompt_in_loss,
)
from lerobot_emma.reasoning.parse import gripper_positions
from lerobot_emma.reasoning.prompts import (
    ecot_prompt,
    emma_x_prompt_ids,
    encode_prompt,
    openvla_prompt_ids,
    pure_prompt,
)
from lerobot_emma.reasoning.targets import action_prefix_ids, build_target

RELEASE_FRAME = 256  # the release's detector finds the gripper in 256 x 256 frames ...
NOT_FOUND = (-1, -1)  # ... and returns this pixel when it does not find it
# Keys `emma_pack_inputs` adds to the observation; `EmmaPolicy` reads them.
PIXEL_VALUES = "observation.emma.pixel_values"
INPUT_IDS = "observation.emma.input_ids"
ATTENTION_MASK = "observation.emma.attention_mask"
LABELS = "observation.emma.labels"
ACTION_MASK = "observation.emma.action_mask"
PROMPT_LENGTH = "observation.emma.prompt_length"
# Training with stale reasoning (`stale_reasoning.py`): per row, the target ids fed as input only.
REUSED_LENGTH = "observation.emma.reused_length"
ACTION_DIM = 7


def backbone_config(config: EmmaConfig) -> OpenVLAConfig:
    """The policy's backbone architecture without loading weights (the image pipeline depends on it):
    `tiny` is shaped by `tiny_layers` and `tiny_patch_size`, a checkpoint by its `config.json`."""
    if config.backbone == TINY_BACKBONE:
        return tiny_config(patch_size=config.tiny_patch_size, num_hidden_layers=config.tiny_layers)
    return OpenVLAConfig.from_json_file(checkpoint_file(config.backbone, "config.json"))


@functools.lru_cache(maxsize=4)
def cached_tokenizer(path: str) -> Any:
    """One tokenizer per path per process: the step is rebuilt on every processor load."""
    return load_llama2_tokenizer(path)


# ----------------------------------------------------------------------------------------- pack step


def pixel_on_grid(xy: Any) -> tuple[int, int] | None:
    """(x, y) fractions of width/height -> the prompt's 224 grid, as the release converts its detector's
    256-frame pixel: `int(x * 224 / 256)`, truncated toward zero and not clamped (an off-frame point stays
    off the grid); None when absent or not finite."""
    if xy is None:
        return None
    values = [float(v) for v in torch.as_tensor(xy).reshape(-1).tolist()]
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        return None
    return tuple(int(v * EMMA_GRID) for v in values)  # type: ignore[return-value]


# The prompt's pixel for a gripper that was not found: the release converts NOT_FOUND like any pixel.
UNKNOWN_ON_GRID = tuple(int(v * EMMA_GRID / RELEASE_FRAME) for v in NOT_FOUND)  # (0, 0)


def _as_list(value: Any, batch: int) -> list[Any]:
    """A batched column (list, tensor or a single value) as `batch` per-row items."""
    if value is None:
        return [None] * batch
    if isinstance(value, str):
        return [value] * batch
    if isinstance(value, torch.Tensor) and value.ndim <= 1 and batch > 1 and value.numel() == 2:
        return [value] * batch
    items = list(value)
    return items if len(items) == batch else [value] * batch


def _frame_indices(index: Any, batch: int) -> list[int]:
    """The batch's absolute frame indices (LeRobot's `index` column), one per row."""
    if index is None:
        raise KeyError("stale reasoning needs each training frame's `index` (LeRobot's batches carry it)")
    values = torch.as_tensor(index).reshape(-1).tolist()
    if len(values) != batch:
        raise ValueError(f"`index` holds {len(values)} frame indices for a batch of {batch}")
    return [int(v) for v in values]


def _action_chunks(action: torch.Tensor, is_pad: torch.Tensor | None, batch: int) -> list[torch.Tensor]:
    """Per row, its (K, 7) actions without the padded ones past the episode's end (the first is real)."""
    chunks = torch.as_tensor(action).reshape(batch, -1, ACTION_DIM)
    if is_pad is None:
        return list(chunks)
    real = ~torch.as_tensor(is_pad, dtype=torch.bool).reshape(batch, -1)
    real[:, 0] = True
    return [chunk[keep] for chunk, keep in zip(chunks, real, strict=True)]


def _ecot_fields(row: dict[str, Any], bins: list[list[int]]) -> CotFields:
    """ECoT's eight tag values from the dataset's `observation.ecot.*` columns (`labels.ecot`, or ECoT's
    release imported as it is)."""
    missing = [column for column in schema.ECOT_COLUMNS if row[column] is None]
    if missing:
        raise KeyError(
            f"--policy.cot_format=ecot trains on the dataset's ECoT columns, and {missing} are not in the "
            "batch: rebuild the dataset with this version of emma-build-dataset (or emma-record-expert)"
        )
    return CotFields(
        task=str(row[schema.ECOT_TASK]),
        plan=str(row[schema.ECOT_PLAN]),
        visible_objects=str(row[schema.ECOT_VISIBLE_OBJECTS]),
        reason=str(row[schema.ECOT_SUBTASK_REASON]),
        subtask=str(row[schema.ECOT_SUBTASK]),
        move_reason=str(row[schema.ECOT_MOVE_REASON]),
        move=str(row[schema.ECOT_MOVE]),
        gripper_positions=gripper_positions(str(row[schema.ECOT_GRIPPER_POSITION])),
        actions=bins,
    )


# A row's name for each observation column it reads; the ECoT columns keep their own names.
ROW_COLUMNS = {
    "gripper": schema.GRIPPER_PX,
    "lookahead": schema.LOOKAHEAD_GRIPPER_PX,
    "subtask": schema.SUBTASK,
    "reason": schema.REASON,
    "motion": schema.MOTION_PLAN,
    "policy_bins": schema.POLICY_BINS,
    "verbatim_prompt": schema.VERBATIM_PROMPT,
    "verbatim_reasoning": schema.VERBATIM_REASONING,
    **{column: column for column in schema.ECOT_COLUMNS},
}
_ROW_NAMES = {column: name for name, column in ROW_COLUMNS.items()}
_TEXT_ROWS = frozenset({"task", "policy_bins", "verbatim_prompt", "verbatim_reasoning"})
_PIXEL_ROWS = frozenset({"gripper", "lookahead"})


def _clean_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row's raw column values (all or some of them) as `target` reads them: strings, pixels on the
    prompt's grid."""
    for name in row.keys() & _TEXT_ROWS:
        row[name] = str(row[name] or "")
    for name in row.keys() & _PIXEL_ROWS:
        row[name] = pixel_on_grid(row[name])
    return row


def _row_fields(columns: dict[str, Any]) -> dict[str, Any]:
    """An earlier frame's reasoning columns (`ReasoningHistory.earlier`) under a row's names, cleaned
    as the batch's own rows are."""
    return _clean_row({_ROW_NAMES[column]: value for column, value in columns.items()})


@ProcessorStepRegistry.register(name="emma_pack_inputs")
@dataclass
class EmmaPackInputsStep(ProcessorStep):
    """Image -> OpenVLA `pixel_values`; task (+ gripper pixel) -> prompt ids; with an action, + CoT target.

    Output (added to the observation): pixel values [B, C, 224, 224], input ids / attention mask / labels /
    action mask [B, L] right-padded, and the prompt length per row. Labels are -100 on the pads and, unless
    `label_mask` keeps it as the format's authors did (ECoT's `release`), on the prompt. Only plain values
    are serialised; the tokenizer is loaded from `tokenizer_path`. `stale` (training only, never saved:
    `make_emma_pre_post_processors` attaches it from the training dataset) makes some rows act on an
    earlier frame's reasoning, fed as input only (`stale_reasoning.py`; their count in `REUSED_LENGTH`).
    """

    tokenizer_path: str = ""
    camera_key: str = "observation.images.image_0"
    cot_format: str = "emma_x"
    label_mask: str = "release"
    gripper_source: str = "dataset"
    without_motion_plan: bool = False
    without_lookahead_gripper: bool = False
    without_grounded_reasoning: bool = False
    vision_backbone_id: str = "dinosiglip-vit-so-224px"
    image_resize_strategy: str = "resize-naive"
    n_action_bins: int = 256
    image_transform: str = "none"
    stale: StaleReasoning | None = field(default=None, repr=False)

    def get_config(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__ if name != "stale"}

    @property
    def tokenizer(self) -> Any:
        return cached_tokenizer(self.tokenizer_path)

    @property
    def ablations(self) -> Ablations:
        return Ablations(
            self.without_motion_plan, self.without_lookahead_gripper, self.without_grounded_reasoning
        )

    @property
    def action_tokenizer(self) -> ActionTokenizer:
        return ActionTokenizer(vocab_size=self.tokenizer.vocab_size, n_bins=self.n_action_bins)

    def prompt_ids(self, task: str, gripper: tuple[int, int] | None, verbatim: str = "") -> list[int]:
        """The format's inference prompt; Emma-X writes the release's [0, 0] for an unknown gripper, and
        a release's own user message where it has one (`verbatim`, `schema.VERBATIM_PROMPT`)."""
        if self.cot_format == "openvla":
            return openvla_prompt_ids(self.tokenizer, task)
        if self.cot_format == "ecot":
            return encode_prompt(self.tokenizer, ecot_prompt(task), append_space_token=False)
        if verbatim:
            return encode_prompt(self.tokenizer, pure_prompt(verbatim), append_space_token=False)
        use = gripper if self.gripper_source == "dataset" and gripper is not None else UNKNOWN_ON_GRID
        return emma_x_prompt_ids(self.tokenizer, task, list(use))

    def target(self, row: dict[str, Any], actions: torch.Tensor) -> tuple[list[int], list[int]]:
        """Target ids and the positions of the action ids in them, for one training row.

        `actions` is (K, 7): this step's action and the next ones, one POLICIES group each (K = 1 unless
        the policy's `chunk_size` is larger). Where the dataset fixes the POLICIES block's bins
        (`schema.POLICY_BINS`, a release's), they are used instead; formats of one action take the first.
        """
        if row["policy_bins"]:
            bins = parse_policy_bins(row["policy_bins"], self.n_action_bins)
        else:
            action_ids = self.action_tokenizer.encode(actions.detach().cpu().double().numpy())
            bins = [ids_to_bins(group, self.action_tokenizer) for group in action_ids.tolist()]
        if self.cot_format != "emma_x":
            bins = bins[:1]
        if self.cot_format == "ecot":
            fields = _ecot_fields(row, bins)
            target = build_target(self.tokenizer, fields, "ecot", self.ablations, self.action_tokenizer)
            return target.ids, target.action_positions
        fields = CotFields(
            subtask=str(row["subtask"] or ""),
            reason=str(row["reason"] or ""),
            gripper_next=row["lookahead"],
            movement=str(row["motion"] or ""),
            actions=bins,
            head=self._verbatim_head(row),
        )
        # A frame whose look-ahead pixel is unknown (NaN) is trained without its NEXT GRIPPER block.
        ablations = self.ablations
        if fields.gripper_next is None and fields.head is None and not ablations.without_lookahead_gripper:
            ablations = Ablations(ablations.without_motion_plan, True, ablations.without_grounded_reasoning)
        target = build_target(self.tokenizer, fields, self.cot_format, ablations, self.action_tokenizer)
        return target.ids, target.action_positions

    def stale_target(
        self,
        stale: StaleReasoning,
        row: dict[str, Any],
        index: int,
        actions: torch.Tensor,
        ids: list[int],
        positions: list[int],
    ) -> tuple[list[int], list[int], int]:
        """The row's target as a reuse of the reasoning of a frame k steps back would make it (the module
        docstring of `stale_reasoning`): (ids, action positions, how many leading ids are input only).
        A fresh draw, or a scope that keeps nothing, leaves the target as it is (0 input-only ids)."""
        steps, scope = stale.draw()
        if not steps:
            return ids, positions, 0
        cut = len(self.kept(ids, scope))
        if not cut:
            return ids, positions, 0
        earlier = stale.history.earlier(index, steps, clamp=scope == "high_level")
        if earlier is NO_REASONING:
            prefix = action_prefix_ids(self.tokenizer, self.cot_format)
        else:
            prefix = self.kept(self.target({**row, **_row_fields(earlier)}, actions)[0], scope)
            if prefix:
                age = min(steps, stale.history.since_start(index))
                prefix = [*age_ids(self.tokenizer, age, stale.age_cap), *prefix]
        if not prefix:
            return ids, positions, 0
        shift = len(prefix) - cut
        return [*prefix, *ids[cut:]], [p + shift for p in positions], len(prefix)

    def kept(self, ids: list[int], scope: str) -> list[int]:
        """What a reuse of `scope` keeps of target ids: inference's own cut (`refresh.reasoning_prefix`)."""
        return reasoning_prefix(ids, self.tokenizer, self.action_tokenizer, self.cot_format, scope)

    def _verbatim_head(self, row: dict[str, Any]) -> str | None:
        """A release's answer the columns cannot render, trained as it is (only without ablations: its
        blocks are not known apart)."""
        if row["verbatim_reasoning"] and self.ablations == Ablations():
            return row["verbatim_reasoning"]
        return None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = dict(transition.get(TransitionKey.OBSERVATION) or {})
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        action = transition.get(TransitionKey.ACTION)
        if self.camera_key not in observation:
            raise KeyError(f"camera {self.camera_key!r} not in the observation (keys: {sorted(observation)})")
        images = observation[self.camera_key]
        batch = images.shape[0]
        rows = self._rows(observation, data, batch)
        chunks = None if action is None else _action_chunks(action, data.get("action_is_pad"), batch)
        stale = self.stale if chunks is not None else None
        indices = _frame_indices(data.get("index"), batch) if stale else [None] * batch
        sequences = []
        for b, row in enumerate(rows):
            prompt = self.prompt_ids(row["task"], row["gripper"], row["verbatim_prompt"])
            ids, positions, reused = [], [], 0
            if chunks is not None:
                ids, positions = self.target(row, chunks[b])
            if stale:
                ids, positions, reused = self.stale_target(stale, row, indices[b], chunks[b], ids, positions)
            sequences.append((prompt, ids, positions, reused))
        observation.update(self._pad(sequences))
        if stale:
            observation[REUSED_LENGTH] = torch.tensor([s[3] for s in sequences], dtype=torch.long)
        observation[PIXEL_VALUES] = preprocess_images(
            self._camera_images(images), self.vision_backbone_id, self.image_resize_strategy
        )
        transition = transition.copy()
        transition[TransitionKey.OBSERVATION] = observation
        return transition

    def _camera_images(self, images: torch.Tensor) -> torch.Tensor | list[np.ndarray]:
        """The batch as the processor gets it: through a released checkpoint's evaluation path first
        (`image_transform`), else as it is."""
        images = images.float().cpu()
        if self.image_transform == "none":
            return images
        return [eval_image(to_uint8_hwc(image), self.image_transform) for image in images]

    def _rows(self, observation: dict[str, Any], data: dict[str, Any], batch: int) -> list[dict[str, Any]]:
        """Per-row task, current and look-ahead gripper pixels and the text targets."""
        columns = {
            "task": _as_list(data.get("task", ""), batch),
            **{name: _as_list(observation.get(column), batch) for name, column in ROW_COLUMNS.items()},
        }
        return [_clean_row({name: values[b] for name, values in columns.items()}) for b in range(batch)]

    def _pad(self, sequences: list[tuple[list[int], list[int], list[int], int]]) -> dict[str, torch.Tensor]:
        """[prompt + target] right-padded, labels -100 on the pads (and the prompt unless it is in the
        loss) and on the target's first `reused` ids (stale reasoning: input only), action mask on action
        ids."""
        length = max(len(p) + len(t) for p, t, _, _ in sequences)
        batch = len(sequences)
        input_ids = torch.full((batch, length), self.tokenizer.pad_token_id, dtype=torch.long)
        attention = torch.zeros((batch, length), dtype=torch.long)
        labels = torch.full((batch, length), IGNORE_INDEX, dtype=torch.long)
        action_mask = torch.zeros((batch, length), dtype=torch.bool)
        first_label = 0 if prompt_in_loss(self.cot_format, self.label_mask) else None
        for b, (prompt, target, positions, reused) in enumerate(sequences):
            row = prompt + target
            input_ids[b, : len(row)] = torch.tensor(row)
            attention[b, : len(row)] = 1
            if target:  # at inference there is nothing to learn
                start = len(prompt) if first_label is None else first_label
                labels[b, start : len(row)] = torch.tensor(row[start:], dtype=torch.long)
                labels[b, len(prompt) : len(prompt) + reused] = IGNORE_INDEX
            action_mask[b, [len(prompt) + p for p in positions]] = True
        prompt_length = torch.tensor([len(p) for p, _, _, _ in sequences], dtype=torch.long)
        return {
            INPUT_IDS: input_ids,
            ATTENTION_MASK: attention,
            LABELS: labels,
            ACTION_MASK: action_mask,
            PROMPT_LENGTH: prompt_length,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


# ----------------------------------------------------------------------------------------- factory


def stale_reasoning(config: EmmaConfig, dataset_meta: Any | None) -> StaleReasoning | None:
    """The stale-reasoning option with the training dataset's reasoning history; None when it is off or
    there is no dataset (a pipeline for inference: it never sees a target)."""
    if not config.stale_reasoning_on or dataset_meta is None:
        return None
    history = ReasoningHistory.from_dataset(dataset_meta.root, config.cot_format)
    scopes = tuple(config.stale_reasoning_scopes)
    return StaleReasoning(
        config.stale_reasoning_prob,
        config.stale_reasoning_max_steps,
        scopes,
        history,
        age_cap=config.reasoning_age_cap,
    )


def make_emma_pre_post_processors(
    config: EmmaConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The Emma pipelines (see the module docstring for the step order and why). `dataset_meta`, the
    training dataset's (else the one `make_policy` left on the config, as LeRobot's GR00T processor reads
    it), is read only for stale reasoning (`stale_reasoning_prob`)."""
    config.validate_features()
    steps = make_default_policy_processor_steps(config, dataset_stats)
    backbone = backbone_config(config)
    pack = EmmaPackInputsStep(
        tokenizer_path=config.resolved_tokenizer_path(),
        camera_key=config.camera_key,
        cot_format=config.cot_format,
        label_mask=config.label_mask,
        gripper_source=config.gripper_source,
        without_motion_plan=config.without_motion_plan,
        without_lookahead_gripper=config.without_lookahead_gripper,
        without_grounded_reasoning=config.without_grounded_reasoning,
        vision_backbone_id=backbone.vision_backbone_id,
        image_resize_strategy=backbone.image_resize_strategy,
        n_action_bins=config.n_action_bins,
        image_transform=config.image_transform,
        stale=stale_reasoning(config, dataset_meta or getattr(config, "_runtime_dataset_meta", None)),
    )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        EmmaStashGripperStep(),
        steps.normalize,
        EmmaClampActionStep(),
        pack,
        steps.to_device,
    ]
    if config.action_statistics == "checkpoint":
        unnormalize = [
            EmmaNormStatsUnnormalizeStep.from_norm_stats(
                backbone.norm_stats, config.unnorm_key, config.n_action_bins
            )
        ]
    else:
        unnormalize = [EmmaStashGripperStep(), steps.unnormalize, EmmaGripperPassthroughStep()]
    output_steps = [*unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
