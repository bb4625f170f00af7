"""Relative-bias attention without a dense heads x N x N mask (hcmodel.attention).

References: the previous implementation's dense bias construction (copied below, meshgrid
based) and SDPA with that explicit mask; a python loop over token pairs for the layout."""
import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from hcmodel.cameras import intrinsics, look_at_w2c
from hcmodel.attention import RelBias, _flex, attention
from hcmodel.config import tiny_config
from hcmodel.layers import RelativePositionBias
from hcmodel.network import HumanCrafter


def old_dense_bias(table, view_bias, views, rows, cols):
    """The dense SDPA mask as built before issue 14 (layers.RelativePositionBias.forward)."""
    yy, xx = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    yy, xx = yy.reshape(-1), xx.reshape(-1)
    dy = yy[:, None] - yy[None, :] + rows - 1
    dx = xx[:, None] - xx[None, :] + cols - 1
    spatial = table[:, dy, dx]
    same = torch.eye(views, dtype=torch.bool)
    view_term = torch.where(same, view_bias[:, 1, None, None], view_bias[:, 0, None, None])
    hw = rows * cols
    bias = spatial[:, None, :, None, :] + view_term[:, :, None, :, None]
    return bias.expand(-1, views, hw, views, hw).reshape(-1, views * hw, views * hw)


def random_bias(H, V, rows, cols, dtype=torch.float64, grad=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(H, 2 * rows - 1, 2 * cols - 1, generator=g, dtype=dtype).requires_grad_(grad)
    vb = torch.randn(H, 2, generator=g, dtype=dtype).requires_grad_(grad)
    return RelBias(table, vb, V, rows, cols)


def test_bias_layout_by_loop():
    H, V, rows, cols = 2, 2, 3, 4
    rb = random_bias(H, V, rows, cols)
    hw = rows * cols
    dense = torch.cat([rb.rows_of(0, 5), rb.rows_of(5, 17), rb.rows_of(17, V * hw)], dim=1)
    for i in range(V * hw):
        for j in range(V * hw):
            vi, ri, ci = i // hw, (i % hw) // cols, i % cols
            vj, rj, cj = j // hw, (j % hw) // cols, j % cols
            want = rb.table[:, ri - rj + rows - 1, ci - cj + cols - 1] + rb.view_bias[:, int(vi == vj)]
            torch.testing.assert_close(dense[:, i, j], want, rtol=0, atol=0)
    torch.testing.assert_close(rb.dense(), dense, rtol=0, atol=0)


@pytest.mark.parametrize("chunk", [1, 5, 7, 100])
def test_chunked_matches_dense_mask_outputs_and_grads(chunk):
    H, V, rows, cols, d, dv = 4, 2, 3, 4, 8, 13
    N = V * rows * cols
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(2, H, N, n, generator=g, dtype=torch.float64, requires_grad=True)
               for n in (d, d, dv))
    rb = random_bias(H, V, rows, cols, grad=True)
    mask = old_dense_bias(rb.table, rb.view_bias, V, rows, cols)
    want = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[None])
    got = attention(q, k, v, rb, "chunked", chunk=chunk)
    torch.testing.assert_close(got, want)
    w = torch.randn(want.shape, generator=g, dtype=torch.float64)
    ref_grads = torch.autograd.grad((want * w).sum(), (q, k, v, rb.table, rb.view_bias))
    got_grads = torch.autograd.grad((got * w).sum(), (q, k, v, rb.table, rb.view_bias))
    for a, b in zip(got_grads, ref_grads):
        torch.testing.assert_close(a, b)


def test_flex_score_mod_matches_dense_mask():
    """The CUDA path's score_mod, run by FlexAttention's eager (unfused) CPU forward."""
    H, V, rows, cols, d, dv = 2, 2, 3, 2, 16, 24
    N = V * rows * cols
    g = torch.Generator().manual_seed(2)
    q, k, v = (torch.randn(1, H, N, n, generator=g) for n in (d, d, dv))
    rb = random_bias(H, V, rows, cols, dtype=torch.float32)
    want = F.scaled_dot_product_attention(
        q, k, v, attn_mask=old_dense_bias(rb.table, rb.view_bias, V, rows, cols)[None])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = _flex(q, k, v, rb, compiled=False)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


class MaxTensor(TorchDispatchMode):
    """Largest tensor any op returns (forward and backward ops both pass through here)."""

    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                self.largest = max(self.largest, t.numel())
        return out


def _model(extra=()):
    cfg = tiny_config(["model.body_prior=none", "model.rel_bias_grid=4", *extra])
    torch.manual_seed(0)
    return HumanCrafter(cfg)


def _inputs(V, S):
    K = intrinsics(22.0 * S / 16, S, S).expand(1, V, 3, 3).clone()
    w2c = torch.stack([look_at_w2c((2.8 * math.sin(a), 0.2, -2.8 * math.cos(a)))
                       for a in torch.linspace(0, math.pi, V + 1)[:-1].tolist()])[None]
    return torch.rand(1, V, 3, S, S, generator=torch.Generator().manual_seed(3)), K, w2c


def test_network_never_builds_heads_by_n_by_n(monkeypatch):
    """Forward and backward of a network whose dense bias would be heads x N² = 4 x 512²
    elements: no op on the chunked path returns a tensor that large (the dense path does)."""
    V, S = 2, 64                                    # tiny preset: P = 4, N = 2 * 16² = 512
    heads, N = 4, V * (S // 4) ** 2
    monkeypatch.setattr("hcmodel.attention.CHUNK_ELEMS", heads * N * N // 8)
    for backend, builds in (("chunked", False), ("dense", True)):
        model = _model([f"model.attention={backend}", "model.use_dino=false"])
        images, K, w2c = _inputs(V, S)
        with MaxTensor() as mt:
            g = model(images, K, w2c).gaussians
            (g.means.sum() + g.features.sum()).backward()
        assert (mt.largest >= heads * N * N) == builds, (backend, mt.largest, heads * N * N)


def test_network_chunked_equals_dense_reference():
    V, S = 2, 16
    outs = []
    for backend in ("dense", "chunked"):
        model = _model([f"model.attention={backend}", "model.use_dino=false"]).double()
        with torch.no_grad():   # a non-trivial bias (zeros at init would hide layout errors)
            for rel in model.rel_bias:
                rel.table.normal_(generator=torch.Generator().manual_seed(4))
                rel.view_bias.normal_(generator=torch.Generator().manual_seed(5))
        images, K, w2c = _inputs(V, S)
        g = model(images.double(), K.double(), w2c.double()).gaussians
        (g.means.sum() + g.sh.sum() + g.features.pow(2).sum()).backward()
        outs.append((g.features.detach(), {n: p.grad for n, p in model.named_parameters()
                                           if p.grad is not None}))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    assert outs[0][1].keys() == outs[1][1].keys() and any("rel_bias" in n for n in outs[0][1])
    for n in outs[0][1]:
        torch.testing.assert_close(outs[1][1][n], outs[0][1][n], msg=n)


def test_bias_table_resized_for_other_grids():
    rel = RelativePositionBias(2, ref_grid=3)
    with torch.no_grad():
        rel.table.copy_(torch.arange(2 * 25, dtype=torch.float32).view(2, 5, 5))
    rb = rel(1, 5, 5)
    assert rb.table.shape == (2, 9, 9) and rb.table[0, 4, 4] == rel.table[0, 2, 2]
    assert math.isclose(float(rb.table[0, 0, 0].detach()), float(rel.table[0, 0, 0].detach()))
