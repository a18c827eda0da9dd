"""When the chain of thought is regenerated, and what each control step decodes (`reasoning_refresh`).

One class per mode behind one interface, `RefreshMode.plan`: given the rows' states and this step's images
and prompts, return each row's action-id groups and the reasoning they came from. `EmmaPolicy` only picks
the class (`refresh_mode`) and keeps the rows' `RowState`; a new mode is one class.

- `ActionsOnly` (`cot_format=openvla`): 7 constrained action ids, nothing to reason.
- `EveryStep`: one full generation per step.
- `EveryNSteps`: the full reasoning every N steps; in between, the kept prefix (`reuse_scope`) is fed back
  after the new prompt and only the rest is generated (with `all_reasoning`, the 7 action ids alone).
- `UntilSegmentEnd`: as `EveryNSteps`, and also as soon as the gripper reaches the predicted look-ahead.
- `Background`: every step acts on the latest complete reasoning (the `all_reasoning` reuse) while the
  next reasoning is generated `background_tokens_per_step` tokens per step in the same forward passes as
  the action ids (continuous batching, `model.streams`). A pending answer starts from the acting prompt's
  own prefill, so it costs no prefill of its own; when it ends and parses, it replaces the reasoning in use,
  else it is counted and dropped, and the next starts on the next step's frame.

Staleness: `RowState.age` is the number of control steps since the frame the reasoning in use was
generated on (0 on the step that generated it). A policy trained with `stale_reasoning_age_input` reads it:
every reuse puts ` AGE: k;` between the prompt and the reused ids (`Reasoner.aged`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from lerobot_emma.model.generation import generate_action_ids, greedy_generate
from lerobot_emma.model.modeling import OpenVLAModel
from lerobot_emma.model.streams import Cut, Stream, advance, allowed_ids_bias, open_streams
from lerobot_emma.policy.configuration_emma import EmmaConfig
from lerobot_emma.policy.stale_reasoning import age_ids
from lerobot_emma.reasoning.action_tokenizer import ActionTokenizer
from lerobot_emma.reasoning.cot import ParsedReasoning, bins_to_ids
from lerobot_emma.reasoning.parse import action_start, parse_generated, tag_start
from lerobot_emma.reasoning.targets import action_prefix_ids

ACTION_DIM = 7
# `reuse_scope=high_level`: the tags that open the regenerated part; everything before the first is reused.
# (`all_reasoning` reuses everything up to the first action id: `parse.action_start`.)
REGENERATED_TAGS = {
    "emma_x": ("MOVEMENT", "POLICIES"),
    "ecot": ("MOVE REASONING", "GRIPPER POSITION", "ACTION"),
}
Groups = list[list[int]]  # action-id groups, 7 ids each


@dataclass
class RowState:
    """What one batch row (one env of a vectorised env) carries between control steps."""

    prefix: list[int] = field(default_factory=list)  # generated reasoning ids to reuse; [] = none yet
    age: int = 0  # control steps since the frame the reasoning in use was generated on
    lookahead_px: tuple[int, int] | None = None  # its NEXT GRIPPER pixel (224 grid)
    queue: Groups = field(default_factory=list)  # action-id groups still to execute
    pending: Stream | None = None  # `Background`: the next reasoning, being generated
    pending_age: int = 0  # control steps since the frame the pending one started on
    dropped: int = 0  # `Background`: pending answers that ended without parsing
    steps: int = 0  # control steps of this episode so far, this one included

    def tick(self) -> None:
        """A control step starts."""
        self.steps += 1
        self.age += 1
        self.pending_age += 1


@dataclass(frozen=True)
class Planned:
    """One row's step: the groups to execute (>= 1) and the reasoning they were decoded with."""

    groups: Groups
    parsed: ParsedReasoning
    staleness: int | None  # steps since the frame its reasoning was generated on; None = no reasoning

    @property
    def refreshed(self) -> bool:
        """The reasoning was generated on this step's frame."""
        return self.staleness == 0


def reasoning_prefix(
    ids: list[int],
    tokenizer: Any,
    action_tokenizer: ActionTokenizer,
    cot_format: str,
    scope: str = "high_level",
) -> list[int]:
    """The generated ids a reuse keeps (`reuse_scope`); [] when there is nothing to keep.

    `high_level`: the ids before the first `REGENERATED_TAGS` tag, cut at the id holding the tag's first
    character (so an ECoT `▁MO` piece goes to the remainder). `all_reasoning`: the ids before the first
    action id, the action marker included, so a reuse decodes nothing but action ids. The ids are kept as
    generated (never re-tokenised), so prompt + prefix is exactly what the model saw.
    """
    if cot_format not in REGENERATED_TAGS:
        return []
    if scope == "all_reasoning":
        cut = action_start(ids, tokenizer, action_tokenizer, cot_format)
    else:
        cut = tag_start(ids, tokenizer, cot_format, REGENERATED_TAGS[cot_format])
    return list(ids[:cut]) if cut else []


@dataclass
class Reasoner:
    """The model calls the modes are made of, for one policy's model, tokenizers and config."""

    model: OpenVLAModel
    tokenizer: Any
    action_tokenizer: ActionTokenizer
    config: EmmaConfig

    def prefix(self, ids: list[int], scope: str | None = None) -> list[int]:
        """`reasoning_prefix` in the policy's format (`scope` defaults to `reuse_scope`)."""
        cfg = self.config
        return reasoning_prefix(
            ids, self.tokenizer, self.action_tokenizer, cfg.cot_format, scope or cfg.reuse_scope
        )

    def aged(self, prompt: Tensor, age: int) -> Tensor:
        """The prompt a reuse of reasoning `age` steps old follows: with ` AGE: k;` after it when the policy
        was trained to read it (`stale_reasoning_age_input`), else as it is."""
        ids = age_ids(self.tokenizer, age, self.config.reasoning_age_cap)
        return torch.cat([prompt.cpu(), torch.as_tensor(ids, dtype=torch.long)]) if ids else prompt

    def parsed(self, ids: list[int], ended: bool) -> ParsedReasoning:
        """The parse of generated ids (an EOS is appended when the row ended)."""
        eos = [self.tokenizer.eos_token_id] if ended else []
        cfg = self.config
        return parse_generated(
            [*ids, *eos], self.tokenizer, self.action_tokenizer, cfg.cot_format, cfg.ablations
        )

    def generate(
        self, pixel_values: Tensor, prompts: list[Tensor], prefixes: list[list[int]]
    ) -> list[tuple[list[int], ParsedReasoning]]:
        """Per row: the generated ids (reused prefix + new) and their parse; never raises on the output.

        Rows with and without a reused prefix are generated apart, because their token budgets differ:
        `max_new_tokens` bounds the whole reasoning, reused prefix included. A reuse of the whole reasoning
        that executes one group decodes only its 7 action ids, as the OpenVLA baseline does.
        """
        actions_only = self.config.reuse_scope == "all_reasoning" and not self.config.execute_action_chunk
        results: list[tuple[list[int], ParsedReasoning]] = [([], ParsedReasoning())] * len(prompts)
        for reuse in (False, True):
            rows = [i for i, prefix in enumerate(prefixes) if bool(prefix) == reuse]
            if rows:
                generate = self.actions_after if reuse and actions_only else self.continuation
                generated = generate(
                    pixel_values[rows], [prompts[i] for i in rows], [prefixes[i] for i in rows]
                )
                for i, result in zip(rows, generated, strict=True):
                    results[i] = result
        return results

    def continuation(
        self, pixel_values: Tensor, prompts: list[Tensor], prefixes: list[list[int]]
    ) -> list[tuple[list[int], ParsedReasoning]]:
        """Greedy continuation of prompt + prefix per row (one batched call), parsed with the prefix."""
        inputs = joined(prompts, prefixes)
        budget = self.model.config.llm_max_length - self.model.num_patches - max(len(i) for i in inputs)
        wanted = self.config.max_new_tokens - max(len(x) for x in prefixes)
        out = greedy_generate(self.model, pixel_values, inputs, max(1, min(wanted, budget)))
        return [
            self._with_parse([*prefix, *seq.tolist()], ended)
            for prefix, seq, ended in zip(prefixes, out.sequences, out.finished.tolist(), strict=True)
        ]

    def actions_after(
        self, pixel_values: Tensor, prompts: list[Tensor], prefixes: list[list[int]]
    ) -> list[tuple[list[int], ParsedReasoning]]:
        """7 action ids after prompt + a prefix that ends at the action marker (decoding restricted to the
        action ids), parsed with the prefix as a finished output: the one group wanted is complete."""
        ids = generate_action_ids(
            self.model, pixel_values, joined(prompts, prefixes), self.action_tokenizer, ACTION_DIM
        )
        return [
            self._with_parse([*prefix, *row], True)
            for prefix, row in zip(prefixes, ids.tolist(), strict=True)
        ]

    def action_groups(
        self, parsed: list[ParsedReasoning], pixel_values: Tensor, prompts: list[Tensor]
    ) -> list[Groups]:
        """Parsed bins -> action-id groups; rows without one get the forced-prefix constrained decode."""
        keep = None if self.config.execute_action_chunk else 1
        plans = [[bins_to_ids(g, self.action_tokenizer) for g in p.actions[:keep]] for p in parsed]
        failed = [i for i, groups in enumerate(plans) if not groups]
        if failed:
            forced = self.forced_actions(pixel_values[failed], [prompts[i] for i in failed])
            for i, ids in zip(failed, forced.tolist(), strict=True):
                plans[i] = [ids]
        return plans

    def forced_actions(self, pixel_values: Tensor, prompts: list[Tensor]) -> Tensor:
        """Constrained action decoding after the prompt + the action marker (`POLICIES:\\n` / `ACTION: `)."""
        marker = self.action_marker()
        return generate_action_ids(
            self.model,
            pixel_values,
            joined(prompts, [marker] * len(prompts)),
            self.action_tokenizer,
            ACTION_DIM,
        )

    def action_marker(self) -> list[int]:
        return list(action_prefix_ids(self.tokenizer, self.config.cot_format))

    def _with_parse(self, ids: list[int], ended: bool) -> tuple[list[int], ParsedReasoning]:
        return ids, self.parsed(ids, ended)


class RefreshMode(ABC):
    """One `reasoning_refresh` mode (see the module docstring)."""

    def __init__(self, config: EmmaConfig) -> None:
        self.config = config

    @abstractmethod
    def plan(
        self,
        reasoner: Reasoner,
        rows: list[RowState],
        pixel_values: Tensor,
        prompts: list[Tensor],
        current_px: list[tuple[int, int] | None],
    ) -> list[Planned]:
        """Per row (in order): what to execute this step; updates the rows' states."""


class ActionsOnly(RefreshMode):
    """`cot_format=openvla`: the 7 action ids after the prompt, decoding restricted to the action ids."""

    def plan(self, reasoner, rows, pixel_values, prompts, current_px) -> list[Planned]:
        ids = generate_action_ids(
            reasoner.model, pixel_values, prompts, reasoner.action_tokenizer, ACTION_DIM
        )
        return [Planned([row], ParsedReasoning(complete=True), None) for row in ids.tolist()]


class EveryNSteps(RefreshMode):
    """The whole reasoning when `needs_refresh`, else a continuation after the kept prefix."""

    keeps_prefix = True

    def needs_refresh(self, row: RowState, current_px: tuple[int, int] | None) -> bool:
        return not row.prefix or row.age >= self.config.reasoning_refresh_steps

    def plan(self, reasoner, rows, pixel_values, prompts, current_px) -> list[Planned]:
        refresh = [self.needs_refresh(row, px) for row, px in zip(rows, current_px, strict=True)]
        prefixes = [[] if fresh else row.prefix for row, fresh in zip(rows, refresh, strict=True)]
        aged = [
            prompt if fresh else reasoner.aged(prompt, row.age)
            for prompt, row, fresh in zip(prompts, rows, refresh, strict=True)
        ]
        results = reasoner.generate(pixel_values, aged, prefixes)
        plans = reasoner.action_groups([parsed for _, parsed in results], pixel_values, prompts)
        for row, fresh, (ids, parsed) in zip(rows, refresh, results, strict=True):
            if fresh:
                row.prefix = reasoner.prefix(ids) if self.keeps_prefix else []
                row.lookahead_px, row.age = parsed.gripper_next, 0
        return [
            Planned(groups, parsed, 0 if fresh else row.age)
            for groups, (_, parsed), fresh, row in zip(plans, results, refresh, rows, strict=True)
        ]


class EveryStep(EveryNSteps):
    """One full generation per control step."""

    keeps_prefix = False

    def needs_refresh(self, row: RowState, current_px: tuple[int, int] | None) -> bool:
        return True


class UntilSegmentEnd(EveryNSteps):
    """As `EveryNSteps`, and also once the gripper is within `segment_end_threshold_px` of the kept
    look-ahead (the predicted segment end is reached); without both pixels, the N-step rule alone."""

    def needs_refresh(self, row: RowState, current_px: tuple[int, int] | None) -> bool:
        if super().needs_refresh(row, current_px):
            return True
        if current_px is None or row.lookahead_px is None:
            return False
        return math.dist(current_px, row.lookahead_px) <= self.config.segment_end_threshold_px


class Background(RefreshMode):
    """Act on the latest complete reasoning while the next one is generated a few tokens per step."""

    def plan(self, reasoner, rows, pixel_values, prompts, current_px) -> list[Planned]:
        generate = self.config.background_first_step == "generate"
        first = [i for i, row in enumerate(rows) if generate and row.steps == 1]
        acting = [i for i in range(len(rows)) if i not in first]
        planned: dict[int, Planned] = {}
        for group, run in ((first, self._generate), (acting, self._act)):
            if group:
                steps = run(
                    reasoner, [rows[i] for i in group], pixel_values[group], [prompts[i] for i in group]
                )
                planned |= zip(group, steps, strict=True)
        for row in rows:
            if row.pending is not None and row.pending.done:
                self._finish(reasoner, row)
        return [planned[i] for i in range(len(rows))]

    @staticmethod
    def _generate(
        reasoner: Reasoner, rows: list[RowState], pixel_values: Tensor, prompts: list[Tensor]
    ) -> list[Planned]:
        """The episode's first step with `background_first_step=generate`: the whole reasoning, then act."""
        results = reasoner.generate(pixel_values, prompts, [[] for _ in rows])
        plans = reasoner.action_groups([parsed for _, parsed in results], pixel_values, prompts)
        for row, (ids, parsed) in zip(rows, results, strict=True):
            row.prefix, row.lookahead_px, row.age = (
                reasoner.prefix(ids, "all_reasoning"),
                parsed.gripper_next,
                0,
            )
        return [Planned(groups, parsed, 0) for groups, (_, parsed) in zip(plans, results, strict=True)]

    def _act(
        self, reasoner: Reasoner, rows: list[RowState], pixel_values: Tensor, prompts: list[Tensor]
    ) -> list[Planned]:
        """The 7 action ids after each row's reasoning (the action marker alone before the first), with
        the pending answers advanced in the same passes and new ones opened on this prefill."""
        model, marker = reasoner.model, reasoner.action_marker()
        prefixes = [row.prefix or marker for row in rows]
        aged = [
            reasoner.aged(prompt, row.age) if row.prefix else prompt
            for prompt, row in zip(prompts, rows, strict=True)
        ]
        inputs = joined(aged, prefixes)
        bias = allowed_ids_bias(model, reasoner.action_tokenizer.token_ids())
        cuts = []
        for row, prompt, full in zip(rows, prompts, inputs, strict=True):
            row_cuts = [Cut(len(full), ACTION_DIM, bias)]
            if row.pending is None:
                budget = min(
                    self.config.max_new_tokens, model.config.llm_max_length - model.num_patches - len(prompt)
                )
                row_cuts.append(Cut(len(prompt), budget, eos_token_id=model.eos_token_id))
            cuts.append(row_cuts)
        opened = open_streams(model, pixel_values, inputs, cuts)
        for row, streams in zip(rows, opened, strict=True):
            if len(streams) > 1:
                row.pending, row.pending_age = streams[1], 0
        actions = [streams[0] for streams in opened]
        pending = [row.pending for row in rows if row.pending is not None]
        k = self.config.background_tokens_per_step
        advance(model, actions + pending, [ACTION_DIM] * len(actions) + [k] * len(pending))
        return [
            Planned([stream.ids], reasoner.parsed([*row.prefix, *stream.ids], True), row.age)
            if row.prefix
            else Planned([stream.ids], no_reasoning(), None)
            for row, stream in zip(rows, actions, strict=True)
        ]

    @staticmethod
    def _finish(reasoner: Reasoner, row: RowState) -> None:
        """A pending answer ended: it becomes the reasoning in use if it parses, else it is dropped."""
        stream, row.pending = row.pending, None
        parsed = reasoner.parsed(stream.ids, stream.ended)
        prefix = reasoner.prefix(stream.ids, "all_reasoning")
        if parsed.complete and prefix:
            row.prefix, row.lookahead_px, row.age = prefix, parsed.gripper_next, row.pending_age
        else:
            row.dropped += 1


def no_reasoning() -> ParsedReasoning:
    return ParsedReasoning(problems=["no complete reasoning yet: acted after the action marker alone"])


MODES: dict[str, type[RefreshMode]] = {
    "every_step": EveryStep,
    "every_n_steps": EveryNSteps,
    "until_segment_end": UntilSegmentEnd,
    "background": Background,
}


def refresh_mode(config: EmmaConfig) -> RefreshMode:
    """The mode `config` asks for (`ActionsOnly` for the OpenVLA format, which has nothing to refresh)."""
    if config.cot_format == "openvla":
        return ActionsOnly(config)
    return MODES[config.reasoning_refresh](config)


def joined(prompts: list[Tensor], prefixes: list[list[int]]) -> list[Tensor]:
    """Per row: prompt ids + reused prefix ids, on the CPU."""
    return [
        torch.cat([p.cpu(), torch.as_tensor(x, dtype=torch.long)])
        for p, x in zip(prompts, prefixes, strict=True)
    ]
