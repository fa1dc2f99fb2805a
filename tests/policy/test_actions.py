import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from recoverfly.config.sim import ActionRanges
from recoverfly.policy.actions import K_MAX, ActionGrammar

G = ActionGrammar(ActionRanges())
N = G.n_bins


def test_bin_edges_and_middle():
    np.testing.assert_array_equal(G.decode_bins([0, 0, 0]), np.float32([0.0, -5.0, -math.pi]))
    np.testing.assert_array_equal(G.decode_bins([98, 98, 98]), np.float32([5.0, 5.0, math.pi]))
    np.testing.assert_allclose(G.decode_bins([49, 49, 49]), [2.5, 0.0, 0.0], atol=0)
    assert G.decode_bins([1, 50, 50])[0] == pytest.approx(5 / 98)


def test_noop_encoding_decodes_to_exact_zero():
    assert G.encode_bins([0.0, 0.0, 0.0]) == (0, 49, 49)
    action = G.decode(G.encode([0.0, 0.0, 0.0]))
    assert action["command"].tolist() == [0.0, 0.0, 0.0] and action["land"] == 0 and action["invalid"] == 0


def test_encode_nearest_and_clip():
    assert G.encode_bins([5 / 98 * 0.49, 0, 0])[0] == 0
    assert G.encode_bins([5 / 98 * 0.51, 0, 0])[0] == 1
    assert G.encode_bins([99.0, -99.0, 7.0]) == (98, 0, 98)
    with pytest.raises(ValueError):
        G.encode_bins([float("nan"), 0, 0])


def test_round_trip_every_bin():
    for i in range(N):
        cmd = G.decode_bins([i, N - 1 - i, i])
        assert G.encode_bins(cmd) == (i, N - 1 - i, i)
        for land in (False, True):
            tokens = G.encode(cmd, land)
            assert len(tokens) == (5 if land else 4)
            out = G.decode(tokens)
            np.testing.assert_array_equal(out["command"], cmd)
            assert out["land"] == int(land) and out["invalid"] == 0


def test_allowed_sets_and_masks():
    assert G.allowed_ids(0) == tuple(range(0, N))
    assert G.allowed_ids(1) == tuple(range(N, 2 * N))
    assert G.allowed_ids(2) == tuple(range(2 * N, 3 * N))
    assert G.allowed_ids(3) == (G.land_id, G.eos_id)
    assert G.allowed_ids(4, G.encode([1, 1, 1], land=True)[:4]) == (G.eos_id,)
    assert G.allowed_ids(4, G.encode([1, 1, 1], land=False)) == ()
    m = G.position_masks()
    assert m.shape == (K_MAX, 3 * N + 2)
    assert m.sum(1).tolist() == [N, N, N, 2, 1]
    assert G.decision_mask(G.encode([1, 1, 1], land=True)) == [True, True, True, True, False]
    assert G.decision_mask(G.encode([1, 1, 1])) == [True, True, True, True, False]


def test_bound_grammar_speaks_vocab_ids():
    ids = list(range(1000, 1000 + 3 * N + 2))
    b = G.bind(ids)
    tokens = b.encode([2.5, 0, 0], land=True)
    assert tokens == [1000 + 49, 1000 + N + 49, 1000 + 2 * N + 49, 1000 + 3 * N, 1000 + 3 * N + 1]
    assert b.decode(tokens)["land"] == 1
    assert b.action_index(torch.tensor([tokens[0], 7, tokens[-1]])).tolist() == [49, -1, 3 * N + 1]


@pytest.mark.parametrize(
    "tokens",
    [
        [],
        [0, N, 2 * N],  # no end
        [N, N, 2 * N, 3 * N + 1],  # vertical bin in the forward slot
        [0, N, 2 * N, 3 * N],  # LAND without EOS
        [0, N, 2 * N, 3 * N, 5],  # LAND then a bin
        [0, N, 2 * N, 0, 3 * N + 1],  # bin where LAND|EOS belongs
        [-3, 10**30, 2 * N, 3 * N + 1],
        [3 * N + 1],
    ],
)
def test_invalid_sequences_decode_to_noop(tokens):
    out = G.decode(tokens)
    assert out == {"command": out["command"], "land": 0, "invalid": 1}
    assert out["command"].dtype == np.float32 and out["command"].tolist() == [0.0, 0.0, 0.0]
    assert not G.is_valid(tokens)


def test_tokens_after_eos_are_ignored():
    tokens = G.encode([1.0, 2.0, 0.5]) + [123]
    assert G.decode(tokens)["invalid"] == 0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(min_value=-(2**70), max_value=2**70) | st.integers(0, 3 * N + 3), max_size=8))
def test_random_sequences_never_crash(tokens):
    out = G.decode(tokens)
    assert set(out) == {"command", "land", "invalid"}
    assert out["command"].shape == (3,) and np.all(np.isfinite(out["command"]))
    assert np.all(out["command"] >= G.lows.astype(np.float32)) and np.all(out["command"] <= G.highs.astype(np.float32))
    assert out["invalid"] == int(not G.is_valid(tokens))
    if out["invalid"]:
        assert out["command"].tolist() == [0.0, 0.0, 0.0] and out["land"] == 0
    else:
        assert G.encode(out["command"], bool(out["land"])) == [int(t) for t in tokens[: 4 + out["land"]]]


def test_serialisation_round_trip():
    b = G.bind(list(range(7, 7 + 3 * N + 2)))
    c = ActionGrammar.from_dict(b.to_dict())
    assert c.token_ids == b.token_ids and c.same_codec(G)
    assert not ActionGrammar(ActionRanges(n_bins=51)).same_codec(G)
    assert not ActionGrammar(ActionRanges(forward=(0.0, 4.0))).same_codec(G)
