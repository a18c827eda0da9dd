"""Continuous batching: streams kept across calls decode exactly as `greedy_generate` does alone."""

from __future__ import annotations

import pytest
from test_generation import prompts_of_lengths

from lerobot_emma.model import generate_action_ids, greedy_generate
from lerobot_emma.model.streams import Cut, advance, allowed_ids_bias, open_streams
from lerobot_emma.reasoning import ActionTokenizer

ACTIONS = ActionTokenizer()


def _alone(model, pixels, prompt, tokens, **kwargs) -> list[int]:
    return (
        greedy_generate(model, pixels[None], [prompt], tokens, stop_at_eos=False, **kwargs)
        .sequences[0]
        .tolist()
    )


def test_streams_advanced_over_several_calls_equal_greedy_generation(tiny_model, pixels):
    prompts = prompts_of_lengths(5, 11)
    streams = [row[0] for row in open_streams(tiny_model, pixels, prompts, [[Cut(5, 20)], [Cut(11, 20)]])]
    for tokens in (3, 1, 5, 3):
        advance(tiny_model, streams, tokens)
    for stream, prompt, image in zip(streams, prompts, pixels, strict=True):
        assert stream.ids == _alone(tiny_model, image, prompt, 12) and not stream.done


def test_a_cut_of_a_longer_prompt_generates_as_that_prefix_alone(tiny_model, pixels):
    prompt = prompts_of_lengths(14, seed=3)[0]
    full, cut = open_streams(tiny_model, pixels[:1], [prompt], [[Cut(14, 6), Cut(9, 6)]])[0]
    advance(tiny_model, [full, cut], 6)
    assert full.ids == _alone(tiny_model, pixels[0], prompt, 6)
    assert cut.ids == _alone(tiny_model, pixels[0], prompt[:9], 6)
    assert full.done and cut.done  # the budget


def test_streams_of_different_ages_share_passes(tiny_model, pixels):
    """An old stream and one opened later ride together; a constrained 7-id row too (the policy's step)."""
    old_prompt, new_prompt = prompts_of_lengths(6, 9, seed=4)
    (old,) = open_streams(tiny_model, pixels[:1], [old_prompt], [[Cut(6, 30)]])[0]
    advance(tiny_model, [old], 4)
    bias = allowed_ids_bias(tiny_model, ACTIONS.token_ids())
    acting, fresh = open_streams(tiny_model, pixels[1:], [new_prompt], [[Cut(9, 7, bias), Cut(5, 30)]])[0]
    passes = advance(tiny_model, [acting, old, fresh], 8)
    assert passes == 8  # the action row needs 6 of them, the others 8
    assert old.ids == _alone(tiny_model, pixels[0], old_prompt, 12)
    assert fresh.ids == _alone(tiny_model, pixels[1], new_prompt[:5], 8)
    expected = generate_action_ids(tiny_model, pixels[1:], [new_prompt], ACTIONS)[0].tolist()
    assert acting.ids == expected and acting.done


def test_a_stream_ends_at_eos_without_it(tiny_model, pixels):
    prompt = prompts_of_lengths(7, seed=5)[0]
    free = _alone(tiny_model, pixels[0], prompt, 8)
    stop = next(k for k in range(1, len(free)) if free[k] not in free[:k])
    (stream,) = open_streams(tiny_model, pixels[:1], [prompt], [[Cut(7, 50, eos_token_id=free[stop])]])[0]
    advance(tiny_model, [stream], 20)
    assert stream.ids == free[:stop] and stream.ended and stream.done


def test_a_cut_outside_the_prompt_is_refused(tiny_model, pixels):
    with pytest.raises(ValueError, match="cut must keep"):
        open_streams(tiny_model, pixels[:1], prompts_of_lengths(4), [[Cut(5, 3)]])
