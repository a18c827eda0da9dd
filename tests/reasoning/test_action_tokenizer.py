"""OpenVLA's action tokenizer: bin edges, clipping, decoding to centres, the 256 Llama-2 ids."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_emma.reasoning import ActionTokenizer

TOK = ActionTokenizer()
EDGES = np.linspace(-1, 1, 256)
CENTRES = (EDGES[:-1] + EDGES[1:]) / 2


def test_ids_are_the_last_256_of_llama2():
    assert (TOK.first_id, TOK.last_id, TOK.action_token_begin_idx) == (31744, 31999, 31743)
    assert TOK.token_ids().tolist() == list(range(31744, 32000))


def test_every_bin_edge_gets_the_id_of_the_bin_it_opens():
    # np.digitize: bins[i - 1] <= x < bins[i] -> i, so edge k opens bin k + 1 -> id 32000 - (k + 1).
    assert TOK.encode(EDGES).tolist() == [32000 - (k + 1) for k in range(256)]
    below = np.nextafter(EDGES[1:], -np.inf)  # just under edges 1..255: still in the bin below
    assert TOK.encode(below).tolist() == [32000 - k for k in range(1, 256)]
    assert TOK.encode(np.array([-1.0, 1.0])).tolist() == [31999, 31744]


def test_out_of_range_actions_are_clipped():
    assert TOK.encode(np.array([-7.0, -1.0000001, 1.0000001, 3.0])).tolist() == [31999, 31999, 31744, 31744]


def test_decode_gives_bin_centres_and_the_top_two_ids_share_one():
    ids = TOK.token_ids()
    values = TOK.decode(ids)
    assert values.dtype == np.float64
    assert values[0] == values[1] == CENTRES[-1]  # 31744 and 31745
    assert np.array_equal(values[1:][::-1], CENTRES)
    np.testing.assert_array_equal(TOK.decode(TOK.encode(CENTRES)), CENTRES)


def test_round_trip_error_is_at_most_one_bin():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(1000, 7))
    error = np.abs(TOK.decode(TOK.encode(actions)) - actions)
    assert error.max() <= 2 / 255 + 1e-12


def test_strict_decode_refuses_non_action_ids_and_lenient_matches_the_reference():
    for bad in (31743, 32000, 2):
        with pytest.raises(ValueError, match="not action ids"):
            TOK.decode(np.array([bad]))
    lenient = TOK.decode(np.array([2, 31743, 32000]), strict=False)
    reference = CENTRES[np.clip(32000 - np.array([2, 31743, 32000]) - 1, 0, 254)]
    np.testing.assert_array_equal(lenient, reference)


def test_torch_in_torch_out():
    actions = torch.tensor([[-1.0, 0.0, 0.5, 1.0]])
    ids = TOK.encode(actions)
    assert ids.dtype == torch.int64 and ids.shape == (1, 4)
    assert ids.tolist() == TOK.encode(actions.numpy()).tolist()
    decoded = TOK.decode(ids)
    assert decoded.dtype == torch.float32 and torch.allclose(decoded, actions, atol=1 / 255)
    assert TOK.is_action(torch.tensor([31743, 31744, 31999, 32000])).tolist() == [False, True, True, False]


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="NaN"):
        TOK.encode(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="integers"):
        TOK.decode(np.array([31744.0]))
    with pytest.raises(ValueError, match="n_bins"):
        ActionTokenizer(vocab_size=100, n_bins=256)


def test_small_vocabularies_use_their_own_last_ids():
    small = ActionTokenizer(vocab_size=512)
    assert small.encode(np.array([-1.0, 1.0])).tolist() == [511, 256]


def test_float32_centres_read_back_as_the_float64_centres_they_round():
    tokenizer = ActionTokenizer()
    centres = tokenizer.decode(np.arange(31744, 32000))  # float64, as the reference's
    assert np.array_equal(tokenizer.exact_centres(centres.astype(np.float32).astype(np.float64)), centres)
    # by hand: bin 0's centre is -1 + 1/255
    assert tokenizer.exact_centres(np.array([np.float32(-1 + 1 / 255)]))[0] == -1 + 1 / 255
    with pytest.raises(ValueError, match="not bin centres"):
        tokenizer.exact_centres(np.array([1 / 255]))  # halfway between the centres 0 and 2/255
