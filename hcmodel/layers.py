"""Transformer pieces: RMSNorm, grouped-query attention with pixel-align aggregation, blocks."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import RelBias, attention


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
    attention call: the weights are never materialised. ``backend`` picks how the relative
    bias is applied (hcmodel.attention). ``project_out=False`` drops the output projection
    (nothing reads the token output, e.g. the last block when only f is decoded).
    """

    def __init__(self, dim: int, heads: int, kv_heads: int, backend: str = "auto",
                 project_out: bool = True):
        super().__init__()
        assert dim % heads == 0 and heads % kv_heads == 0
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, dim // heads
        self.backend = backend
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * kv_heads * self.head_dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False) if project_out else None

    def qk(self, x):
        """Queries [B,H,N,dh] and keys expanded to the H query heads [B,H,N,dh]."""
        B, N, _ = x.shape
        q = self.q(x).view(B, N, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(x).view(B, N, 2, self.kv_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        group = self.heads // self.kv_heads
        return q, k.repeat_interleave(group, dim=1), v.repeat_interleave(group, dim=1)

    def forward(self, x, bias: RelBias | torch.Tensor | None = None, aux=None):
        """x [B,N,dim], bias a RelBias (or a reference mask broadcastable to [B,H,N,N]), aux
        [B,N,A] -> (out [B,N,dim] or None without output projection, aux_out [B,N,A] or None)."""
        B, N, D = x.shape
        q, k, v = self.qk(x)
        if self.out is None:
            v = v[..., :0]          # only the aux stream is read
        if aux is not None:
            A = aux.shape[-1]
            aux_heads = aux.view(B, N, self.heads, A // self.heads).transpose(1, 2).to(v.dtype)
            v = torch.cat([v, aux_heads], dim=-1)
        o = attention(q, k, v, bias, self.backend)
        out = None
        if self.out is not None:
            out = self.out(o[..., :self.head_dim].transpose(1, 2).reshape(B, N, D))
        aux_out = None
        if aux is not None:
            aux_out = o[..., o.shape[-1] - A // self.heads:].transpose(1, 2).reshape(B, N, A).to(aux.dtype)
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

    def forward(self, views: int, rows: int, cols: int) -> RelBias:
        """The compact bias for this grid (never the [H, N, N] tensor: RelBias.dense() is the
        reference the tests use)."""
        table = self.table
        if (2 * rows - 1, 2 * cols - 1) != tuple(table.shape[-2:]):
            table = F.interpolate(table[None], size=(2 * rows - 1, 2 * cols - 1), mode="bilinear",
                                  align_corners=True)[0]
        return RelBias(table, self.view_bias, views, rows, cols)


class Block(nn.Module):
    """Pre-norm (RMS) GQA block + GELU FFN. ``feats`` (pixel-align stream) is updated as
    f <- (f + A f) / 2 with A this block's attention weights: a convex combination of DINO
    features, so the stream stays in DINO's feature space.

    ``tokens_out=False`` (the last block when only f is decoded): the token update (attention
    output projection, norm2, FFN) is not built, as nothing would read it; forward returns
    x unchanged. No parameter without a gradient, so DDP needs no unused-parameter scan."""

    def __init__(self, dim: int, heads: int, kv_heads: int, ffn_ratio: float,
                 attention: str = "auto", tokens_out: bool = True):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = GroupedQueryAttention(dim, heads, kv_heads, attention, project_out=tokens_out)
        self.norm2 = RMSNorm(dim) if tokens_out else None
        self.ffn = FeedForward(dim, ffn_ratio) if tokens_out else None

    def forward(self, x, bias=None, feats=None):
        h, agg = self.attn(self.norm1(x), bias, feats)
        if self.ffn is not None:
            x = x + h
            x = x + self.ffn(self.norm2(x))
        if feats is not None:
            feats = 0.5 * (feats + agg)
        return x, feats
