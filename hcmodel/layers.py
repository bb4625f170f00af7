"""Transformer pieces: RMSNorm, grouped-query attention with pixel-align aggregation, blocks."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return F.rms_norm(x, (x.shape[-1],), self.weight, self.eps)


class GroupedQueryAttention(nn.Module):
    """softmax(Q K^T / sqrt(d_head) + B) V with ``kv_heads`` key/value heads shared by groups of
    query heads. With ``aux`` given (pixel-align aggregation), the same attention weights are
    applied to ``aux`` split across the query heads (value = aux, no projection), in the same
    scaled_dot_product_attention call: the weights are never materialised.
    """

    def __init__(self, dim: int, heads: int, kv_heads: int):
        super().__init__()
        assert dim % heads == 0 and heads % kv_heads == 0
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, dim // heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * kv_heads * self.head_dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)

    def qk(self, x):
        """Queries [B,H,N,dh] and keys expanded to the H query heads [B,H,N,dh]."""
        B, N, _ = x.shape
        q = self.q(x).view(B, N, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(x).view(B, N, 2, self.kv_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        group = self.heads // self.kv_heads
        return q, k.repeat_interleave(group, dim=1), v.repeat_interleave(group, dim=1)

    def forward(self, x, bias=None, aux=None):
        """x [B,N,dim], bias broadcastable to [B,H,N,N], aux [B,N,A] -> (out [B,N,dim], aux_out)."""
        B, N, D = x.shape
        q, k, v = self.qk(x)
        if aux is not None:
            A = aux.shape[-1]
            aux_heads = aux.view(B, N, self.heads, A // self.heads).transpose(1, 2).to(v.dtype)
            v = torch.cat([v, aux_heads], dim=-1)
        if bias is not None:
            bias = bias.to(q.dtype)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        out = self.out(o[..., :self.head_dim].transpose(1, 2).reshape(B, N, D))
        aux_out = None
        if aux is not None:
            aux_out = o[..., self.head_dim:].transpose(1, 2).reshape(B, N, A).to(aux.dtype)
        return out, aux_out


class FeedForward(nn.Module):
    def __init__(self, dim: int, ratio: float):
        super().__init__()
        hidden = int(dim * ratio)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class RelativePositionBias(nn.Module):
    """Learnable B[h, i, j] for tokens on V stacked h x w grids.

    B = table[head, dy, dx] (2D offset between the tokens' grid cells, views share the grid)
      + view_bias[head, same_view]. The table is stored for a ``ref_grid`` x ``ref_grid`` token
    map and resized bilinearly (align_corners, i.e. in normalised offset units) for other grid
    sizes, so training at 256 px and fine-tuning at 512 px share parameters.
    """

    def __init__(self, heads: int, ref_grid: int):
        super().__init__()
        self.ref_grid = ref_grid
        self.table = nn.Parameter(torch.zeros(heads, 2 * ref_grid - 1, 2 * ref_grid - 1))
        self.view_bias = nn.Parameter(torch.zeros(heads, 2))

    def forward(self, views: int, rows: int, cols: int) -> torch.Tensor:
        table = self.table
        if (2 * rows - 1, 2 * cols - 1) != tuple(table.shape[-2:]):
            table = F.interpolate(table[None], size=(2 * rows - 1, 2 * cols - 1), mode="bilinear",
                                  align_corners=True)[0]
        yy, xx = torch.meshgrid(torch.arange(rows, device=table.device),
                                torch.arange(cols, device=table.device), indexing="ij")
        yy, xx = yy.reshape(-1), xx.reshape(-1)
        dy = yy[:, None] - yy[None, :] + rows - 1
        dx = xx[:, None] - xx[None, :] + cols - 1
        spatial = table[:, dy, dx]                                   # [H, hw, hw]
        same = torch.eye(views, dtype=torch.bool, device=table.device)
        view_term = torch.where(same, self.view_bias[:, 1, None, None], self.view_bias[:, 0, None, None])
        hw = rows * cols
        bias = spatial[:, None, :, None, :] + view_term[:, :, None, :, None]   # [H,V,hw,V,hw]
        return bias.expand(-1, views, hw, views, hw).reshape(-1, views * hw, views * hw)


class Block(nn.Module):
    """Pre-norm (RMS) GQA block + GELU FFN. ``feats`` (pixel-align stream) is updated as
    f <- (f + A f) / 2 with A this block's attention weights: a convex combination of DINO
    features, so the stream stays in DINO's feature space."""

    def __init__(self, dim: int, heads: int, kv_heads: int, ffn_ratio: float):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = GroupedQueryAttention(dim, heads, kv_heads)
        self.norm2 = RMSNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio)

    def forward(self, x, bias=None, feats=None):
        h, agg = self.attn(self.norm1(x), bias, feats)
        x = x + h
        x = x + self.ffn(self.norm2(x))
        if feats is not None:
            feats = 0.5 * (feats + agg)
        return x, feats
