"""Attention with the learnable relative position bias B computed inside the attention.

B[h, i, j] = table[h, dy(i, j), dx(i, j)] + view_bias[h, same_view(i, j)] for tokens on V
stacked rows x cols grids. Materialising B as an SDPA mask costs heads x N x N floats per block
(N = V (H/P)²: 8 x 8192² x 4 B = 2.1 GB at 512² with two views) and rules out the fused
kernels, so it is never built here:

- ``flex`` (CUDA): FlexAttention with a ``score_mod`` that reads the small per-head table
  (compiled; scores stay in the kernel's registers).
- ``chunked`` (CPU, and CUDA without FlexAttention): query blocks of ``chunk`` rows; each
  block's [heads, chunk, N] bias is gathered from the table, used by SDPA and, under autograd,
  recomputed in backward (activation checkpointing per block), so at most one block's bias
  exists at a time. FlexAttention has no CPU backward in torch 2.13, hence this path.
- ``dense``: the full [heads, N, N] mask through SDPA: the reference the tests compare with
  (and the "before" row of bench/bench_scale.py). Never chosen by ``auto``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

BACKENDS = ("auto", "flex", "chunked", "dense")
CHUNK_ELEMS = 1 << 24   # bias elements per query block (64 MiB in fp32)


@dataclass
class RelBias:
    """The compact form of B: a per-head offset table resized to this grid + a view term."""
    table: torch.Tensor       # [H, 2 rows - 1, 2 cols - 1]
    view_bias: torch.Tensor   # [H, 2]: (other view, same view)
    views: int
    rows: int
    cols: int

    @property
    def tokens(self) -> int:
        return self.views * self.rows * self.cols

    def rows_of(self, start: int, stop: int) -> torch.Tensor:
        """B[:, start:stop, :] as a dense [H, stop - start, N] tensor (one query block).

        The spatial term depends only on positions within a view, so it is gathered once for
        the block's rows against one view's keys ([H, rows, hw]) and reused for every key
        view, each plus that view's same/other term."""
        dev = self.table.device
        hw = self.rows * self.cols
        width = 2 * self.cols - 1
        q = torch.arange(start, stop, device=dev)
        k = torch.arange(hw, device=dev)
        # flat index of (dy + rows - 1, dx + cols - 1) = a(query) - b(key)
        a = ((q % hw) // self.cols + self.rows - 1) * width + q % self.cols + self.cols - 1
        b = (k // self.cols) * width + k % self.cols
        spatial = self.table.flatten(1)[:, a[:, None] - b[None, :]]           # [H, n, hw]
        q_view = q // hw
        parts = [spatial + torch.where(q_view == v, self.view_bias[:, 1, None],
                                       self.view_bias[:, 0, None])[:, :, None]
                 for v in range(self.views)]
        return torch.cat(parts, dim=2) if self.views > 1 else parts[0]

    def dense(self) -> torch.Tensor:
        """All of B, [H, N, N] (the reference; memory heads x N²). Built like the dense SDPA
        mask before issue 14: a [H, hw, hw] spatial gather broadcast over view pairs."""
        dev = self.table.device
        yy, xx = torch.meshgrid(torch.arange(self.rows, device=dev),
                                torch.arange(self.cols, device=dev), indexing="ij")
        yy, xx = yy.reshape(-1), xx.reshape(-1)
        spatial = self.table[:, yy[:, None] - yy[None, :] + self.rows - 1,
                             xx[:, None] - xx[None, :] + self.cols - 1]          # [H, hw, hw]
        same = torch.eye(self.views, dtype=torch.bool, device=dev)
        view = torch.where(same, self.view_bias[:, 1, None, None], self.view_bias[:, 0, None, None])
        hw, V = self.rows * self.cols, self.views
        return (spatial[:, None, :, None, :] + view[:, :, None, :, None]).reshape(-1, V * hw, V * hw)


def flex_available() -> bool:
    try:
        from torch.nn.attention.flex_attention import flex_attention  # noqa: F401
    except Exception:
        return False
    return torch.cuda.is_available()


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"model.attention must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "flex" if device.type == "cuda" and flex_available() else "chunked"
    return backend


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
              bias: RelBias | torch.Tensor | None = None, backend: str = "auto",
              chunk: int | None = None) -> torch.Tensor:
    """softmax(q kᵀ / sqrt(d) + B) v for q, k [B,H,N,d], v [B,H,N,dv] (dv may differ from d).

    ``bias`` is a :class:`RelBias`, an explicit mask tensor broadcastable to [B,H,N,N]
    (reference use only) or None. ``chunk``: query rows per block on the chunked path
    (default: CHUNK_ELEMS / (H N))."""
    if bias is None:
        return F.scaled_dot_product_attention(q, k, v)
    if isinstance(bias, torch.Tensor):
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype))
    backend = resolve_backend(backend, q.device)
    if backend == "dense":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias.dense()[None].to(q.dtype))
    if backend == "flex":
        return _flex(q, k, v, bias)
    return _chunked(q, k, v, bias, chunk)


def _block(q_blk, k, v, table, view_bias, start, grid):
    rb = RelBias(table, view_bias, *grid)
    mask = rb.rows_of(start, start + q_blk.shape[-2])[None].to(q_blk.dtype)
    return F.scaled_dot_product_attention(q_blk, k, v, attn_mask=mask)


def _chunked(q, k, v, bias: RelBias, chunk: int | None):
    H, N = q.shape[1], q.shape[2]
    chunk = chunk or max(1, CHUNK_ELEMS // (H * N))
    grid = (bias.views, bias.rows, bias.cols)
    recompute = torch.is_grad_enabled() and any(
        t.requires_grad for t in (q, k, v, bias.table, bias.view_bias))
    outs = []
    for start in range(0, N, chunk):
        args = (q[:, :, start:start + chunk], k, v, bias.table, bias.view_bias, start, grid)
        if recompute:  # keep only the inputs; the block's bias is rebuilt in backward
            outs.append(checkpoint(_block, *args, use_reentrant=False))
        else:
            outs.append(_block(*args))
    return torch.cat(outs, dim=2)


def relative_score_mod(table: torch.Tensor, view_bias: torch.Tensor, rows: int, cols: int):
    """FlexAttention score_mod adding B[h, q_idx, kv_idx] from the compact table."""
    hw = rows * cols

    def score_mod(score, b, h, q_idx, kv_idx):
        q_rem, k_rem = q_idx % hw, kv_idx % hw
        dy = q_rem // cols - k_rem // cols + (rows - 1)
        dx = q_rem % cols - k_rem % cols + (cols - 1)
        view = torch.where(q_idx // hw == kv_idx // hw, view_bias[h, 1], view_bias[h, 0])
        return score + table[h, dy, dx] + view

    return score_mod


def _flex_attention_rel(q, k, v, table, view_bias, rows: int, cols: int):
    from torch.nn.attention.flex_attention import flex_attention
    return flex_attention(q, k, v, score_mod=relative_score_mod(table, view_bias, rows, cols))


_COMPILED = None


def _compiled_flex():
    # compile the function that builds the score_mod (not flex_attention alone): the closure is
    # then traced, not guarded on, so a new table every step does not recompile
    global _COMPILED
    if _COMPILED is None:
        _COMPILED = torch.compile(_flex_attention_rel, dynamic=False)
    return _COMPILED


def _flex(q, k, v, bias: RelBias, compiled: bool = True):
    dv = v.shape[-1]
    # the Triton template wants head dims >= 16 (powers of two are its fast case); zero
    # columns of v change nothing and are sliced off
    padded = max(16, 1 << (dv - 1).bit_length())
    if padded != dv:
        v = F.pad(v, (0, padded - dv))
    fn = _compiled_flex() if compiled else _flex_attention_rel
    out = fn(q, k, v, bias.table.float(), bias.view_bias.float(), bias.rows, bias.cols)
    return out[..., :dv]
