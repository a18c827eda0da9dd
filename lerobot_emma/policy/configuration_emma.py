"""Configuration of the Emma policy (`--policy.type=emma`).

LeRobot finds the policy (`modeling_emma.EmmaPolicy`) and its processors (`processor_emma`) next to this
module by naming convention.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

from lerobot_emma.model.configuration import TINY_PATCH_SIZES
from lerobot_emma.model.eval_images import EVAL_IMAGE_TRANSFORMS
from lerobot_emma.reasoning.cot import LABEL_MASKS, Ablations
from lerobot_emma.reasoning.gripper_conventions import GRIPPER_TRANSFORMS
from lerobot_emma.utils.paths import shared_dir

COT_FORMATS = ("emma_x", "ecot", "openvla")
ACTION_STATISTICS = ("dataset", "checkpoint")
# `--policy.preset`: how each released checkpoint's authors run it (docs/simulation.md, "Evaluate a released
# checkpoint"). A preset sets these fields where they are left at their defaults; a flag given beside it wins.
RELEASE_PRESETS: dict[str, dict[str, object]] = {
    # declare-lab/Emma-X: its robot loop (`experiments/robot/bridge/run_bridgev2_eval.py`): the Emma-X prompt
    # with the CURRENT GRIPPER pixel, every POLICIES action executed before it looks again, bridge_orig.
    "emma_x_release": {
        "cot_format": "emma_x",
        "execute_action_chunk": True,
        "max_new_tokens": 512,
        "action_statistics": "checkpoint",
        "unnorm_key": "bridge_orig",
        "image_transform": "emma_x_robot",
        "gripper_source": "dataset",
    },
    # openvla/openvla-7b on the Bridge twins, as SimplerEnv's OpenVLA policy runs it: one action per image.
    "openvla_release": {
        "cot_format": "openvla",
        "max_new_tokens": 7,
        "action_statistics": "checkpoint",
        "unnorm_key": "bridge_orig",
        "image_transform": "openvla_simpler",
        "gripper_source": "none",
    },
    # openvla/openvla-7b-finetuned-libero-*, as OpenVLA's LIBERO script runs them (their one norm_stats
    # entry, `<suite>_no_noops`; LeRobot's LIBERO agentview camera; the gripper turned to robosuite's sign).
    "openvla_libero_release": {
        "cot_format": "openvla",
        "camera_key": "observation.images.image",
        "max_new_tokens": 7,
        "action_statistics": "checkpoint",
        "unnorm_key": "",
        "image_transform": "openvla_libero",
        "gripper_source": "none",
        "gripper_transform": "bridge_to_libero",
    },
}
GRIPPER_SOURCES = ("dataset", "none")
REASONING_REFRESHES = ("every_step", "every_n_steps", "until_segment_end", "background")
BACKGROUND_FIRST_STEPS = ("generate", "act")
REUSE_SCOPES = ("high_level", "all_reasoning")
LORA_TARGETS = ("llm", "all_linear")
TINY_BACKBONE = "tiny"
LABEL_PREFIXES = ("observation.emma.", "observation.ecot.")  # the datasets' label columns
logger = logging.getLogger(__name__)


@PreTrainedConfig.register_subclass("emma")
@dataclass
class EmmaConfig(PreTrainedConfig):
    """Emma-X: an OpenVLA backbone that writes a grounded chain of thought, then 7-D action tokens."""

    # Backbone checkpoint, loaded with `OpenVLAModel.from_pretrained`: a Hub repo id (`openvla/openvla-7b`,
    # `declare-lab/Emma-X`) or a local folder in the same layout; `tiny` = a random `model.tiny_config()`
    # model (tests, demos; nothing to download).
    backbone: str = "openvla/openvla-7b"
    # `tiny` only: decoder layers of the random Llama (hidden 64). 2 keeps tests fast; the sim study's
    # policies fit their demonstrations far better with 4 (docs/simulation.md).
    tiny_layers: int = 2
    # `tiny` only: patch size of the random ViTs, 14 (256 image tokens, as OpenVLA's towers) or 28 (64
    # tokens: a decoder pass over the image 4 times shorter; the CPU sim study's default).
    tiny_patch_size: int = 14
    # Llama-2 tokenizer: a folder holding `tokenizer.model` or the file itself. Empty = the backbone's
    # `tokenizer.model` (of a Hub id, only that file is downloaded), or for `tiny`
    # `$EMMA_SHARED/data/llama2_tokenizer/tokenizer.model` (there is no folder to look in).
    tokenizer_path: str = ""
    # Dataset/env image key the policy looks at (Bridge's over-the-shoulder camera).
    camera_key: str = "observation.images.image_0"
    # Chain-of-thought layout: `emma_x` (REASONING/SUBTASK/NEXT GRIPPER/MOVEMENT/POLICIES blocks), `ecot`
    # (ECoT tags) or `openvla` (no reasoning, actions only: the baseline).
    cot_format: str = "emma_x"
    # Which tokens carry the loss: `release` = as each format's authors trained it (ECoT: the whole
    # sequence, prompt included, its labels being its input ids; Emma-X: the answer after `Out:`; OpenVLA:
    # the action ids and EOS); `answer` = the answer only for every format (ECoT's prompt masked too).
    label_mask: str = "release"
    # The paper's ablations (`reasoning.cot.Ablations`): drop the MOVEMENT block, the NEXT GRIPPER block,
    # or the REASONING + SUBTASK blocks from the target (ECoT: the matching tags).
    without_motion_plan: bool = False
    without_lookahead_gripper: bool = False
    without_grounded_reasoning: bool = False
    # Where the prompt's CURRENT GRIPPER pixel comes from: `dataset` reads `observation.emma.gripper_px`
    # (falls back to [0, 0], the release's "not found" (-1, -1) on its grid, when absent or NaN); `none`
    # always writes [0, 0]. Off-frame pixels are written unclamped, as the release does.
    gripper_source: str = "dataset"
    # Upper bound on generated tokens per reasoning step (reasoning + action tokens).
    max_new_tokens: int = 512
    # Run a released checkpoint as its authors do: `emma_x_release`, `openvla_release` (the Bridge sim) or
    # `openvla_libero_release`; empty = none. It sets the fields of `RELEASE_PRESETS` left at their
    # defaults (prompt format, chunk execution, token budget, action statistics, image path, gripper).
    preset: str = ""
    # Which statistics turn the predicted actions back into robot units: `dataset` = the dataset's q01/q99
    # (LeRobot's unnormaliser; `lerobot-train --policy.path` swaps in its own dataset's); `checkpoint` = the
    # backbone checkpoint's own `norm_stats[unnorm_key]`, bit for bit as OpenVLA's `predict_action`, for a
    # released checkpoint run without fine-tuning (the processor is built with them; exported by
    # `emma-export-base`).
    action_statistics: str = "dataset"
    # `checkpoint` statistics: the `norm_stats` entry (`bridge_orig` on Bridge); empty = the checkpoint's
    # only one. An absent or ambiguous key is an error naming the choices.
    unnorm_key: str = ""
    # How the camera frame is resized before OpenVLA's processor (`model.eval_images`): `none` (the
    # processor's own resize only, as training), or a released checkpoint's evaluation path:
    # `openvla_simpler`, `openvla_robot`, `emma_x_robot`, `openvla_libero`.
    image_transform: str = "none"
    # When the reasoning is regenerated (latency is Emma-X's named limitation: a full chain of thought per
    # control step is ~120 tokens against OpenVLA's 7):
    # - `every_step`: one full generation per control step.
    # - `every_n_steps`: the full reasoning every `reasoning_refresh_steps` steps; in between the cached
    #   high-level prefix (Emma-X: REASONING/SUBTASK and NEXT GRIPPER; ECoT: everything before
    #   `MOVE REASONING:` / `GRIPPER POSITION:`, ECoT's prompt freezing) is fed back after the new prompt and
    #   only the low-level part (MOVEMENT + POLICIES / the rest) is generated. OpenVLA has nothing to reuse.
    # - `until_segment_end`: as `every_n_steps`, but also refresh as soon as the current gripper pixel
    #   (`observation.emma.gripper_px`) is within `segment_end_threshold_px` of the cached NEXT GRIPPER
    #   look-ahead, i.e. the predicted segment end is reached; without both pixels, the N-step rule alone.
    # - `background`: every step acts on the latest complete reasoning (the `all_reasoning` reuse: its 7
    #   action ids after the cached reasoning), while the next reasoning is generated on a recent frame,
    #   `background_tokens_per_step` tokens per step, in the same forward passes as the action ids; it
    #   replaces the one in use once it ends and parses (`refresh.Background`). No step runs a full
    #   generation (with `background_first_step=generate`, the episode's first does).
    # (`refresh.py` has one class per mode.)
    reasoning_refresh: str = "every_step"
    # N of `every_n_steps`, and the longest reuse of `until_segment_end` (5 = ECoT's `max_freezing_time`).
    reasoning_refresh_steps: int = 5
    # `until_segment_end`: distance on the 224 grid at which the look-ahead counts as reached.
    segment_end_threshold_px: float = 10.0
    # `background`: tokens of the pending reasoning generated per control step. The 7 action ids take 6
    # forward passes, which the pending row shares; each token beyond 6 costs a pass of its own. At 6 a
    # ~140-id Emma-X answer is ready every ~24 steps; 8 gives ~18 steps for two more passes per step.
    background_tokens_per_step: int = 6
    # `background`, the episode's first steps, before any reasoning exists: `act` after the action marker
    # alone, unreasoned as OpenVLA, until the first background answer is in (every step bounded; the first
    # ~24 steps without reasoning); `generate` the whole reasoning on the first step and act on it (a
    # reasoned start, for one full-generation step while the robot is still at its start).
    background_first_step: str = "act"
    # What a reuse keeps: `high_level` = everything before the low-level part (Emma-X: REASONING, SUBTASK,
    # NEXT GRIPPER; MOVEMENT + POLICIES are regenerated); `all_reasoning` = the movement and the action
    # marker too, so a reuse decodes only action ids: 7, as OpenVLA, unless `execute_action_chunk` (ECoT's
    # frozen reasoning: the cheapest, but the movement text then lags).
    reuse_scope: str = "high_level"
    # Emma-X training targets: the POLICIES block holds the actions of steps t .. t + chunk_size - 1 as
    # `;`-separated groups (LeRobot loads them through `action_delta_indices`; groups past the episode's end
    # are left out). 1 = the release's single policy; more makes `execute_action_chunk` worth it.
    chunk_size: int = 1
    # Execute every valid 7-id group of Emma-X's POLICIES block, one per `select_action` call, before
    # generating again (the release's robot loop runs them all); `False` executes only the first.
    execute_action_chunk: bool = False
    # What the env's gripper value means: `none` hands over the prediction as trained (Bridge: 1 = open,
    # 0 = closed); `bridge_to_libero` maps a Bridge checkpoint's to robosuite's -1 = open, +1 = close
    # (LeRobot's LIBERO env; `reasoning.gripper_conventions`).
    gripper_transform: str = "none"
    # Training only: shift each action id *fed* to the model (teacher forcing) with probability
    # `action_input_noise_prob` by up to this many bins (uniform, never 0), the labels unchanged; 0 = off
    # (OpenVLA's recipe). On few demonstrations the decoder otherwise learns to read the frame off the
    # previous action ids instead of the image: one bin wrong in x at inference, and y, z and the gripper
    # of another frame follow. See the sim study in docs/benchmarks.md.
    action_input_noise_bins: int = 0
    action_input_noise_prob: float = 0.5
    # Training only: weight each target token's cross-entropy by (1 - p) ** focal_gamma, p the target's
    # probability (the weight is not differentiated; Lin et al.'s focal weighting); 0 = plain cross-entropy
    # (OpenVLA's recipe). Fitted tokens then stop drowning the few hard ones; measured in the sim study
    # (docs/simulation.md, item 20), whose default no longer needs it once the labels were fixed (item 21).
    focal_gamma: float = 0.0
    # Training only: act on reasoning written for an earlier frame (`policy/stale_reasoning.py`), as the
    # refresh modes do at inference (`every_n_steps` reuses the high level up to N - 1 steps old,
    # `background` all of it ~24-48 steps old, and acts after the action marker alone before its first
    # answer). With this probability a sample's reasoning is the one of the frame k steps back (k uniform
    # in 1..`stale_reasoning_max_steps`), kept as a reuse of a scope drawn from `stale_reasoning_scopes`
    # keeps it and fed as input, its labels masked; the rest (`high_level`: MOVEMENT and the actions;
    # `all_reasoning`: the actions) is this frame's own target. Before the episode's first frame an
    # `all_reasoning` sample keeps the action marker alone. 0 (either) = off: every sample fresh, as before.
    # Applied by the preprocessor `lerobot-train` builds for `--policy.type=emma`, from the training
    # dataset's frames; one loaded from a checkpoint (`--policy.path`, `emma-export-base` folders) is handed
    # no dataset, and training refuses it (internal LoRA, `--policy.lora_rank`, is the adapter path here).
    stale_reasoning_prob: float = 0.0
    stale_reasoning_max_steps: int = 0
    stale_reasoning_scopes: list[str] = field(default_factory=lambda: list(REUSE_SCOPES))
    # Write how old a reused reasoning is, ` AGE: k;` between the prompt and the reasoning (k = control
    # steps since the frame it was generated for, capped at `stale_reasoning_max_steps`), in the stale
    # training samples and in every reuse at inference; a fresh reasoning gets nothing, so age 0 is plain
    # training. It tells a stale sample from a fresh one; measured on the sim study it does not restore
    # the success (docs/simulation.md, item 25). Our own marker: no release has it.
    stale_reasoning_age_input: bool = False
    # Number of uniform action bins on [-1, 1] (OpenVLA's action tokenizer uses 256).
    n_action_bins: int = 256
    # Parameter dtype of the backbone; `lerobot-train` maps it to accelerate's mixed precision.
    dtype: str = "bfloat16"
    # Internal LoRA (`lerobot-train --policy.type=emma --policy.lora_rank=32`): the rank of the peft LoRA
    # adapters put on the backbone when the policy is built; 0 = off (full fine-tuning). OpenVLA's recipe is
    # r=32. Only the adapters train, and checkpoints hold only them: `from_pretrained` rebuilds the frozen
    # base from `backbone` (the random `tiny` base is seeded, so it rebuilds identically). To put adapters
    # on a LeRobot checkpoint use `--peft.r` on an `emma-export-base` folder instead; the two do not combine.
    lora_rank: int = 0
    # LoRA scale numerator (scale = alpha / rank); OpenVLA uses min(rank, 16).
    lora_alpha: int = 16
    # Dropout on the LoRA input (OpenVLA: 0).
    lora_dropout: float = 0.0
    # The linear layers that get adapters, here and as the default `--peft.target_modules`:
    # - `llm`: every linear layer of the Llama decoder (q/k/v/o, gate/up/down projections). The vision
    #   backbone, the projector, the embeddings and the LM head stay frozen, so the backward pass stops at
    #   the LLM's input.
    # - `all_linear`: OpenVLA's `all-linear` recipe: also the ViT blocks and the projector, but not the LM
    #   head and not the modules the forward never reads (last ViT block, SigLIP's pooling head).
    lora_targets: str = "llm"
    # Training only: recompute the activations of the ViT blocks and the Llama layers in the backward pass
    # instead of keeping them (`OpenVLAModel.set_gradient_checkpointing`), for the 7B on a GPU: activation
    # memory for compute. Same loss and gradients; `scripts/bench_checkpointing.py` measures both.
    gradient_checkpointing: bool = False
    # On CPU: keep freed memory in the process for reuse (glibc's `mallopt`, process-wide, set when the policy
    # is built; `lerobot_emma.policy.cpu_memory`). Every training step frees and reallocates the same large
    # tensors; without it they come back as fresh pages the kernel must fault in and zero, every step. The
    # process then keeps its peak heap. False leaves the C allocator as it is.
    keep_freed_memory: bool = True
    # Images are fed as-is (the processor resizes/normalises like OpenVLA); state and action use q01/q99
    # bounds, i.e. OpenVLA's BOUNDS_Q99.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.QUANTILES,
            "ACTION": NormalizationMode.QUANTILES,
        }
    )
    # Optimiser: the OpenVLA LoRA recipe (AdamW, constant learning rate 5e-4, no weight decay).
    optimizer_lr: float = 5e-4
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0
    # Learning-rate schedule: 0 = constant (OpenVLA's recipe). N > 0 = linear warm-up over
    # `scheduler_warmup_steps`, then a cosine decay from `optimizer_lr` to `scheduler_decay_lr` over N steps
    # (LeRobot's `cosine_decay_with_warmup`, which shrinks both to fit a shorter run). A decaying rate is
    # what lets a small model trained from scratch fit its demonstrations precisely.
    scheduler_decay_steps: int = 0
    scheduler_warmup_steps: int = 0
    scheduler_decay_lr: float = 1e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        self._apply_preset()
        if self.action_statistics not in ACTION_STATISTICS:
            raise ValueError(
                f"action_statistics must be one of {ACTION_STATISTICS}, got {self.action_statistics!r}"
            )
        if self.image_transform not in EVAL_IMAGE_TRANSFORMS:
            raise ValueError(
                f"image_transform must be one of {EVAL_IMAGE_TRANSFORMS}, got {self.image_transform!r}"
            )
        if self.cot_format not in COT_FORMATS:
            raise ValueError(f"cot_format must be one of {COT_FORMATS}, got {self.cot_format!r}")
        if self.label_mask not in LABEL_MASKS:
            raise ValueError(f"label_mask must be one of {LABEL_MASKS}, got {self.label_mask!r}")
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"dtype must be 'bfloat16' or 'float32', got {self.dtype!r}")
        if self.n_action_bins < 2:
            raise ValueError(f"n_action_bins must be >= 2, got {self.n_action_bins}")
        if self.tiny_layers < 1:
            raise ValueError(f"tiny_layers must be >= 1, got {self.tiny_layers}")
        if self.tiny_patch_size not in TINY_PATCH_SIZES:
            raise ValueError(f"tiny_patch_size must be one of {TINY_PATCH_SIZES}, got {self.tiny_patch_size}")
        if self.gripper_source not in GRIPPER_SOURCES:
            raise ValueError(f"gripper_source must be one of {GRIPPER_SOURCES}, got {self.gripper_source!r}")
        if self.reasoning_refresh not in REASONING_REFRESHES:
            raise ValueError(
                f"reasoning_refresh must be one of {', '.join(REASONING_REFRESHES)}, "
                f"got {self.reasoning_refresh!r}"
            )
        if self.reuse_scope not in REUSE_SCOPES:
            raise ValueError(f"reuse_scope must be one of {REUSE_SCOPES}, got {self.reuse_scope!r}")
        if self.gripper_transform not in GRIPPER_TRANSFORMS:
            raise ValueError(
                f"gripper_transform must be one of {GRIPPER_TRANSFORMS}, got {self.gripper_transform!r}"
            )
        if self.background_first_step not in BACKGROUND_FIRST_STEPS:
            raise ValueError(
                f"background_first_step must be one of {BACKGROUND_FIRST_STEPS}, "
                f"got {self.background_first_step!r}"
            )
        if self.background_tokens_per_step < 1:
            raise ValueError(
                f"background_tokens_per_step must be >= 1, got {self.background_tokens_per_step}"
            )
        if self.reasoning_refresh == "background" and self.execute_action_chunk:
            raise ValueError(
                "reasoning_refresh='background' acts on one action group per step (its 7 ids after the "
                "cached reasoning); it does not combine with execute_action_chunk"
            )
        if self.reasoning_refresh_steps < 1:
            raise ValueError(f"reasoning_refresh_steps must be >= 1, got {self.reasoning_refresh_steps}")
        if not self.segment_end_threshold_px >= 0:
            raise ValueError(f"segment_end_threshold_px must be >= 0, got {self.segment_end_threshold_px}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.chunk_size > 1 and self.cot_format != "emma_x":
            raise ValueError(
                f"chunk_size > 1 needs cot_format='emma_x' (only its POLICIES block holds several actions), "
                f"got {self.cot_format!r}"
            )
        if not self.focal_gamma >= 0:
            raise ValueError(f"focal_gamma must be >= 0 (0 = plain cross-entropy), got {self.focal_gamma}")
        if self.action_input_noise_bins < 0 or not 0 <= self.action_input_noise_prob <= 1:
            raise ValueError(
                "need action_input_noise_bins >= 0 and 0 <= action_input_noise_prob <= 1, got "
                f"{self.action_input_noise_bins} and {self.action_input_noise_prob}"
            )
        self._validate_stale_reasoning()
        if self.max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {self.max_new_tokens}")
        if (
            self.scheduler_decay_steps < 0
            or not 0 <= self.scheduler_warmup_steps <= self.scheduler_decay_steps
        ):
            raise ValueError(
                "need scheduler_decay_steps >= 0 (0 = constant lr) and 0 <= scheduler_warmup_steps <= "
                f"scheduler_decay_steps, got {self.scheduler_decay_steps} and {self.scheduler_warmup_steps}"
            )
        self._validate_lora()

    def _apply_preset(self) -> None:
        """Set the preset's fields that are still at their defaults; say which flags override it."""
        if not self.preset:
            return
        if self.preset not in RELEASE_PRESETS:
            raise ValueError(f"preset must be one of {sorted(RELEASE_PRESETS)} or empty, got {self.preset!r}")
        logger.info("emma: preset %s (%s)", self.preset, RELEASE_PRESETS[self.preset])
        defaults = {f.name: f.default for f in fields(self)}
        for name, value in RELEASE_PRESETS[self.preset].items():
            current = getattr(self, name)
            if current == defaults[name]:
                setattr(self, name, value)
            elif current != value:
                logger.warning("--policy.%s=%r overrides preset %s's %r", name, current, self.preset, value)

    def _validate_stale_reasoning(self) -> None:
        if not 0 <= self.stale_reasoning_prob <= 1 or self.stale_reasoning_max_steps < 0:
            raise ValueError(
                "need 0 <= stale_reasoning_prob <= 1 and stale_reasoning_max_steps >= 0, got "
                f"{self.stale_reasoning_prob} and {self.stale_reasoning_max_steps}"
            )
        unknown = [s for s in self.stale_reasoning_scopes if s not in REUSE_SCOPES]
        if unknown or not self.stale_reasoning_scopes:
            raise ValueError(
                f"stale_reasoning_scopes must be one or more of {REUSE_SCOPES}, "
                f"got {self.stale_reasoning_scopes}"
            )
        if self.stale_reasoning_on and self.cot_format == "openvla":
            raise ValueError("stale_reasoning_prob needs a reasoning format: cot_format='openvla' has none")
        if self.stale_reasoning_age_input and not self.stale_reasoning_max_steps:
            raise ValueError(
                "stale_reasoning_age_input needs stale_reasoning_max_steps > 0: the ages written are capped "
                "there, at the oldest the policy was trained on"
            )

    @property
    def stale_reasoning_on(self) -> bool:
        return bool(self.stale_reasoning_prob and self.stale_reasoning_max_steps)

    @property
    def reasoning_age_cap(self) -> int:
        """The oldest age written before a reused reasoning (`stale_reasoning_age_input`); 0 = none."""
        return self.stale_reasoning_max_steps if self.stale_reasoning_age_input else 0

    def _validate_lora(self) -> None:
        if self.lora_rank < 0:
            raise ValueError(f"lora_rank must be >= 0 (0 = no LoRA), got {self.lora_rank}")
        if self.lora_alpha <= 0:
            raise ValueError(f"lora_alpha must be > 0, got {self.lora_alpha}")
        if not 0 <= self.lora_dropout < 1:
            raise ValueError(f"lora_dropout must be in [0, 1), got {self.lora_dropout}")
        if self.lora_targets not in LORA_TARGETS:
            raise ValueError(f"lora_targets must be one of {LORA_TARGETS}, got {self.lora_targets!r}")
        if self.lora_rank and self.use_peft:
            raise ValueError(
                "internal LoRA (lora_rank > 0) and --peft adapters do not combine: use --policy.lora_rank "
                "to train adapters from `backbone`, or --peft.r on an emma-export-base checkpoint"
            )

    @property
    def ablations(self) -> Ablations:
        return Ablations(
            without_motion_plan=self.without_motion_plan,
            without_lookahead_gripper=self.without_lookahead_gripper,
            without_grounded_reasoning=self.without_grounded_reasoning,
        )

    def resolved_tokenizer_path(self) -> str:
        """`tokenizer_path`, else the tiny default or the backbone's `tokenizer.model` (of a Hub id, only
        that file is downloaded)."""
        if self.tokenizer_path:
            return self.tokenizer_path
        if self.backbone == TINY_BACKBONE:
            return str(shared_dir() / "data" / "llama2_tokenizer" / "tokenizer.model")
        from lerobot_emma.model.loading import checkpoint_file  # keeps huggingface_hub out of import

        return str(checkpoint_file(self.backbone, "tokenizer.model"))

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int] | None:
        return list(range(self.chunk_size)) if self.chunk_size > 1 else None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        if not self.scheduler_decay_steps:
            return None
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    def validate_features(self) -> None:
        """The policy needs its camera among the inputs and a 7-D action among the outputs.

        The label columns (`observation.emma.*`, `observation.ecot.*`) are removed from `input_features`:
        they are training targets and a raw gripper pixel, read by the `emma_pack_inputs` step, and the
        normaliser must not touch them (it cannot handle strings, and would rescale the pixel fractions).
        """
        for key in [k for k in self.input_features if k.startswith(LABEL_PREFIXES)]:
            del self.input_features[key]
        if self.input_features and self.camera_key not in self.input_features:
            cameras = [k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL]
            raise ValueError(f"camera_key {self.camera_key!r} is not an input feature; cameras: {cameras}")
        action = (self.output_features or {}).get("action")
        if action is not None and tuple(action.shape) != (7,):
            raise ValueError(
                f"Emma predicts 7-D Bridge actions, but the action feature has shape {action.shape}"
            )
