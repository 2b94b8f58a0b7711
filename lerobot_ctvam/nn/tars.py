"""TARS: the Thalamic Action Routing Stream decoder layer (paper eqs. tars_streams .. tars_ffn).

Action tokens X (the queries) attend to four streams: self (X itself), aq (learnable action queries),
dense ([D_l; S]: fused patch tokens and proprio tokens) and task ({r}). Each stream has its own
LayerNorm and K/V projection. The attention mode decides how the streams are normalised:

- "tars": one softmax per stream, outputs summed with gates (gamma_self = gamma_task = 1,
  gamma_aq and gamma_dense learned), the paper's method;
- "shared_softmax": per-stream K/V but one softmax over all tokens (VLA-Adapter's bridge attention,
  eq. shared_softmax), which carries the length bias of eq. length_bias;
- "plain": one K/V projection and one softmax over all tokens, a standard transformer.

The K/V of the aq, dense and task streams do not depend on the flow time or on the noised actions,
so `memory_kv` computes them once per chunk and `forward` reuses them in every Euler step.
"""

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

STREAMS = ("self", "aq", "dense", "task")
MEMORY_STREAMS = ("aq", "dense", "task")

KV = tuple[Tensor, Tensor]  # each (B, n_heads, M, d_head)


class StreamKV(nn.Module):
    """K, V = LN(M) W_k, LN(M) W_v, split into heads."""

    def __init__(self, dim: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.norm = nn.LayerNorm(dim)
        self.kv = nn.Linear(dim, 2 * dim)

    def forward(self, tokens: Tensor) -> KV:
        b, m, d = tokens.shape
        kv = self.kv(self.norm(tokens)).view(b, m, 2, self.n_heads, d // self.n_heads)
        return kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)


class TARSAttention(nn.Module):
    def __init__(self, dim: int, n_heads: int, mode: str, gate_init: float):
        super().__init__()
        if mode not in ("tars", "shared_softmax", "plain"):
            raise ValueError(f"Unknown attention mode '{mode}'; use 'tars', 'shared_softmax' or 'plain'.")
        self.mode = mode
        self.n_heads = n_heads
        self.norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        # "plain" has one K/V projection for every stream. It is registered once, not under each stream's
        # name: safetensors keeps one copy of tied tensors, and the checkpoint would then lack the aliases.
        if mode == "plain":
            self.kv = StreamKV(dim, n_heads)
        else:
            self.kv = nn.ModuleDict({b: StreamKV(dim, n_heads) for b in STREAMS})
        if mode == "tars":
            self.gate_aq = nn.Parameter(torch.tensor(float(gate_init)))
            self.gate_dense = nn.Parameter(torch.tensor(float(gate_init)))
        self.out = nn.Linear(dim, dim)

    def stream_kv(self, stream: str) -> StreamKV:
        return self.kv if self.mode == "plain" else self.kv[stream]

    def gates(self) -> dict[str, Tensor | float]:
        return {"self": 1.0, "aq": self.gate_aq, "dense": self.gate_dense, "task": 1.0}

    def memory_kv(self, memories: dict[str, Tensor]) -> dict[str, KV]:
        """K/V of the memory streams, (B, M_b, d) tokens each -> reusable across flow steps."""
        return {b: self.stream_kv(b)(memories[b]) for b in MEMORY_STREAMS}

    def _query_and_streams(self, x: Tensor, memory_kv: dict[str, KV]) -> tuple[Tensor, dict[str, KV]]:
        b, h, d = x.shape
        q = self.q(self.norm(x)).view(b, h, self.n_heads, d // self.n_heads).transpose(1, 2)
        streams = {"self": self.stream_kv("self")(x)}
        for name in MEMORY_STREAMS:
            k, v = memory_kv[name]
            streams[name] = (k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1))  # aq K/V has batch 1
        return q, streams

    def forward(self, x: Tensor, memory_kv: dict[str, KV]) -> Tensor:
        """x (B, H, d) action tokens -> (B, H, d) attention update (before the residual)."""
        q, streams = self._query_and_streams(x, memory_kv)
        if self.mode == "tars":
            gates = self.gates()
            mixed = sum(gates[b] * F.scaled_dot_product_attention(q, *streams[b]) for b in STREAMS)
        else:
            k = torch.cat([streams[b][0] for b in STREAMS], dim=2)
            v = torch.cat([streams[b][1] for b in STREAMS], dim=2)
            mixed = F.scaled_dot_product_attention(q, k, v)
        b, _, h, _ = mixed.shape
        return self.out(mixed.transpose(1, 2).reshape(b, h, -1))

    def attention_probabilities(self, x: Tensor, memory_kv: dict[str, KV]) -> dict[str, Tensor]:
        """Explicit attention weights per stream, (B, n_heads, H, M_b), for inspection and tests.

        In "tars" mode each stream's weights sum to one; in the shared modes all streams together do.
        """
        q, streams = self._query_and_streams(x, memory_kv)
        scale = 1.0 / math.sqrt(q.shape[-1])
        scores = {b: (q @ streams[b][0].transpose(-1, -2)) * scale for b in STREAMS}
        if self.mode == "tars":
            return {b: s.softmax(dim=-1) for b, s in scores.items()}
        joint = torch.cat(list(scores.values()), dim=-1).softmax(dim=-1)
        sizes = [s.shape[-1] for s in scores.values()]
        return dict(zip(STREAMS, joint.split(sizes, dim=-1), strict=True))


class TARSLayer(nn.Module):
    """X^ = X + (sum_b gamma_b A_b) W_o;  X' = X^ + FFN(LN(X^) + e(tau))."""

    def __init__(self, dim: int, n_heads: int, dim_feedforward: int, mode: str, gate_init: float, dropout: float):
        super().__init__()
        self.attn = TARSAttention(dim, n_heads, mode, gate_init)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, dim_feedforward), nn.GELU(), nn.Dropout(dropout), nn.Linear(dim_feedforward, dim)
        )

    def forward(self, x: Tensor, memory_kv: dict[str, KV], time_emb: Tensor) -> Tensor:
        """x (B, H, d), time_emb (B, 1, d) for one flow time per chunk or (B, H, d) for one per action -> (B, H, d)."""
        x = x + self.attn(x, memory_kv)
        return x + self.ffn(self.norm_ffn(x) + time_emb)
