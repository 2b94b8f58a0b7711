"""Wrist-query fusion: wrist tokens query the primary view's tokens (paper eq. appendix_wrist_query_fusion)."""

from torch import Tensor, nn


class WristQueryFusionBlock(nn.Module):
    """F <- F + MHA(LN(F), LN(Z_pri), LN(Z_pri)); F <- F + MLP(LN(F))."""

    def __init__(self, dim: int, n_heads: int, dim_feedforward: int, dropout: float):
        super().__init__()
        self.norm_query = nn.LayerNorm(dim)
        self.norm_memory = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, n_heads, dropout=dropout, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, dim_feedforward), nn.GELU(), nn.Dropout(dropout), nn.Linear(dim_feedforward, dim)
        )

    def forward(self, wrist: Tensor, primary: Tensor) -> Tensor:
        memory = self.norm_memory(primary)
        wrist = wrist + self.attn(self.norm_query(wrist), memory, memory, need_weights=False)[0]
        return wrist + self.mlp(self.norm_mlp(wrist))


class WristQueryFusion(nn.Module):
    """M_f fusion blocks; (N, T, d) wrist and primary tokens -> (N, T, d) fused tokens."""

    def __init__(self, dim: int, n_heads: int, dim_feedforward: int, n_blocks: int, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(
            WristQueryFusionBlock(dim, n_heads, dim_feedforward, dropout) for _ in range(n_blocks)
        )

    def forward(self, wrist: Tensor, primary: Tensor) -> Tensor:
        fused = wrist
        for block in self.blocks:
            fused = block(fused, primary)
        return fused
