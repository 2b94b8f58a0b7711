"""TARS attention: per-stream softmax, gates, and the length bias of a shared softmax."""

import pytest
import torch

from lerobot_ctvam.nn.tars import STREAMS, TARSAttention

DIM, HEADS, H = 32, 4, 8


def memories(batch=2, n_dense=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "aq": torch.randn(1, 6, DIM, generator=g),
        "dense": torch.randn(batch, n_dense, DIM, generator=g),
        "task": torch.randn(batch, 1, DIM, generator=g),
    }, torch.randn(batch, H, DIM, generator=g)


@pytest.fixture(params=["tars", "shared_softmax", "plain"])
def attn(request):
    torch.manual_seed(0)
    return TARSAttention(DIM, HEADS, request.param, gate_init=0.7).eval()


def test_each_stream_softmax_sums_to_one_in_tars():
    torch.manual_seed(0)
    attn = TARSAttention(DIM, HEADS, "tars", gate_init=1.0)
    mem, x = memories()
    probs = attn.attention_probabilities(x, attn.memory_kv(mem))
    assert set(probs) == set(STREAMS)
    for name, p in probs.items():
        torch.testing.assert_close(p.sum(-1), torch.ones_like(p.sum(-1)), msg=f"stream {name}")


@pytest.mark.parametrize("mode", ["shared_softmax", "plain"])
def test_shared_modes_normalise_over_all_streams_jointly(mode):
    torch.manual_seed(0)
    attn = TARSAttention(DIM, HEADS, mode, gate_init=1.0)
    mem, x = memories()
    probs = attn.attention_probabilities(x, attn.memory_kv(mem))
    total = sum(p.sum(-1) for p in probs.values())
    torch.testing.assert_close(total, torch.ones_like(total))
    assert (probs["task"].sum(-1) < 0.99).all()  # the single task token competes with everything else


def test_explicit_probabilities_reproduce_forward(attn):
    """attention_probabilities describes exactly what forward computes (gates included)."""
    mem, x = memories()
    kv = attn.memory_kv(mem)
    probs = attn.attention_probabilities(x, kv)
    _, streams = attn._query_and_streams(x, kv)
    gates = attn.gates() if attn.mode == "tars" else dict.fromkeys(STREAMS, 1.0)
    mixed = sum(gates[b] * probs[b] @ streams[b][1] for b in STREAMS)
    expected = attn.out(mixed.transpose(1, 2).reshape(x.shape[0], H, DIM))
    torch.testing.assert_close(attn(x, kv), expected, rtol=1e-5, atol=1e-5)


def test_duplicating_dense_tokens_leaves_tars_unchanged_but_shifts_shared_softmax():
    """The paper's length bias: a shared softmax gives a stream more mass just for having more tokens."""
    mem, x = memories()
    doubled = {**mem, "dense": torch.cat([mem["dense"], mem["dense"]], dim=1)}
    outputs = {}
    for mode in ("tars", "shared_softmax"):
        torch.manual_seed(0)
        attn = TARSAttention(DIM, HEADS, mode, gate_init=1.0)
        outputs[mode] = (attn(x, attn.memory_kv(mem)), attn(x, attn.memory_kv(doubled)))
    torch.testing.assert_close(*outputs["tars"], rtol=1e-5, atol=1e-6)
    assert (outputs["shared_softmax"][0] - outputs["shared_softmax"][1]).abs().max() > 1e-3


def test_gates_scale_their_stream():
    torch.manual_seed(0)
    attn = TARSAttention(DIM, HEADS, "tars", gate_init=1.0)
    mem, x = memories()
    kv = attn.memory_kv(mem)
    before = attn(x, kv)
    with torch.no_grad():
        attn.gate_dense.fill_(0.0)
    without_dense = attn(x, kv)
    mem_other = {**mem, "dense": torch.randn_like(mem["dense"])}
    torch.testing.assert_close(without_dense, attn(x, attn.memory_kv(mem_other)))  # dense no longer matters
    assert (before - without_dense).abs().max() > 1e-4


def test_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="attention mode"):
        TARSAttention(DIM, HEADS, "bogus", gate_init=1.0)
