"""Tile-based, differentiable Gaussian compositing in pure torch (the CPU backend).

Work is organised like the 3DGS CUDA rasterizer: every projected splat is binned into the
16x16 pixel tiles its support rectangle touches, (tile, splat) pairs are sorted by tile and
then by depth, and each tile composites only its own list front to back. Tiles are processed
in chunks whose padded size (tiles x pixels x splats) stays under ``chunk_elems``, so memory
scales with the number of (tile, splat) pairs, not with pixels x Gaussians. Everything after
binning is ordinary autograd.
"""
from __future__ import annotations

import math

import torch

from .projection import ALPHA_THRESHOLD, MAX_ALPHA

TRANSMITTANCE_MIN = 1e-4  # stop compositing a pixel once T would drop below this (3DGS)


@torch.no_grad()
def bin_splats(means2d, radii, depths, valid, width: int, height: int, tile_size: int):
    """Sorted (tile, splat) pairs. Inputs [M,N,...] over M = batch*views images.

    Returns (pair_gid, tile_counts, tile_starts, n_tiles_x, n_tiles_y) where pair_gid holds flat
    indices m*N+n sorted by global tile id (m*tiles + ty*ntx + tx) and, within a tile, by depth.
    """
    M, N = depths.shape
    ntx = math.ceil(width / tile_size)
    nty = math.ceil(height / tile_size)
    tiles = ntx * nty
    m_idx, n_idx = valid.nonzero(as_tuple=True)
    d = depths[m_idx, n_idx]
    order = torch.sort(d, stable=True).indices          # global depth order, ties by index
    m_idx, n_idx = m_idx[order], n_idx[order]
    u = means2d[m_idx, n_idx, 0]
    v = means2d[m_idx, n_idx, 1]
    r = radii[m_idx, n_idx]
    # pixel centres ix + 0.5 inside [u - r, u + r]
    ix0 = torch.ceil(u - r - 0.5).clamp(0, width - 1)
    ix1 = torch.floor(u + r - 0.5).clamp(0, width - 1)
    iy0 = torch.ceil(v - r - 0.5).clamp(0, height - 1)
    iy1 = torch.floor(v + r - 0.5).clamp(0, height - 1)
    nonempty = (torch.floor(u + r - 0.5) >= 0) & (torch.ceil(u - r - 0.5) <= width - 1) & \
               (torch.floor(v + r - 0.5) >= 0) & (torch.ceil(v - r - 0.5) <= height - 1) & \
               (ix0 <= ix1) & (iy0 <= iy1)
    tx0 = (ix0 // tile_size).long()
    tx1 = (ix1 // tile_size).long()
    ty0 = (iy0 // tile_size).long()
    ty1 = (iy1 // tile_size).long()
    nx = tx1 - tx0 + 1
    cnt = torch.where(nonempty, nx * (ty1 - ty0 + 1), torch.zeros_like(nx))
    total = int(cnt.sum())
    src = torch.repeat_interleave(torch.arange(cnt.numel(), device=cnt.device), cnt)
    first = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(total, device=cnt.device) - first[src]
    tx = tx0[src] + local % nx[src]
    ty = ty0[src] + torch.div(local, nx[src], rounding_mode="floor")
    key = m_idx[src] * tiles + ty * ntx + tx
    perm = torch.sort(key, stable=True).indices
    pair_gid = (m_idx * N + n_idx)[src][perm]
    counts = torch.bincount(key, minlength=M * tiles)
    starts = torch.cumsum(counts, 0) - counts
    return pair_gid, counts, starts, ntx, nty


def _tile_alpha(mx, my, con, op, cols, rows):
    """alpha [n, T*T, L] for splats (mx, my, con, op: [n, L(, 3)]) on the tile pixel grid.

    The quadratic form is separable over pixel rows/columns of a tile, so only two full-size
    passes are needed to get the exponent (instead of forming d for every pixel-splat pair).
    """
    n, L = mx.shape
    dx = mx[:, None, :] - cols[:, :, None]                                   # [n,Tc,L]
    dy = my[:, None, :] - rows[:, :, None]                                   # [n,Tr,L]
    a, b, c = con[..., 0][:, None], con[..., 1][:, None], con[..., 2][:, None]
    qx = -0.5 * a * dx * dx
    qy = -0.5 * c * dy * dy
    bx = b * dx
    power = torch.addcmul(qy[:, :, None] + qx[:, None], dy[:, :, None], bx[:, None], value=-1.0)
    alpha = (op[:, None, None, :] * torch.exp(power)).clamp(max=MAX_ALPHA)
    alpha = torch.where(alpha >= ALPHA_THRESHOLD, alpha, torch.zeros((), dtype=alpha.dtype))
    return alpha.reshape(n, -1, L)


def rasterize_tiles(means2d, conics, opacities, depths, radii, valid, values,
                    width: int, height: int, tile_size: int = 16, chunk_elems: int = 1 << 22,
                    segment: int = 128):
    """Composite values [M,N,C] -> (image [M,H,W,C], alpha [M,H,W]) with per-tile sorting.

    Each tile's depth-sorted list is walked in segments of ``segment`` splats carrying the
    transmittance; a tile leaves the loop once all its pixels have T < 1e-4 (the same early
    stop as the CUDA kernels, so the result is unchanged). A chunk holds
    chunk_elems / (tile_size^2 * segment) tiles.
    """
    M, N, C = values.shape
    T = tile_size
    P = T * T
    pair_gid, counts, starts, ntx, nty = bin_splats(means2d, radii, depths, valid,
                                                    width, height, tile_size)
    tiles = ntx * nty
    flat_m2d = means2d.reshape(M * N, 2)
    flat_con = conics.reshape(M * N, 3)
    flat_op = opacities.reshape(M * N)
    flat_val = values.reshape(M * N, C)
    dtype, device = values.dtype, values.device
    log_t_min = math.log(TRANSMITTANCE_MIN)

    busy = counts.nonzero(as_tuple=True)[0]
    busy = busy[torch.sort(counts[busy], stable=True).indices]  # similar lengths per chunk
    per_chunk = max(1, chunk_elems // (P * segment))
    offs = torch.arange(T, device=device, dtype=dtype) + 0.5
    pix = torch.arange(P, device=device)
    outputs, out_tiles = [], []
    for c0 in range(0, busy.numel(), per_chunk):
        tid = busy[c0:c0 + per_chunk]
        n = tid.numel()
        cnt, st = counts[tid], starts[tid]
        local = tid % tiles
        tile_x = (local % ntx) * T
        tile_y = torch.div(local, ntx, rounding_mode="floor") * T
        cols = tile_x.to(dtype)[:, None] + offs                              # [n,T]
        rows = tile_y.to(dtype)[:, None] + offs
        inside = ((tile_x[:, None] + pix % T) < width) & \
                 ((tile_y[:, None] + torch.div(pix, T, rounding_mode="floor")) < height)
        acc = values.new_zeros(n, P, C)
        acc_alpha = values.new_zeros(n, P)
        log_t = values.new_zeros(n, P)
        active = torch.arange(n, device=device)
        max_cnt = int(cnt.max())
        for s in range(0, max_cnt, segment):
            active = active[cnt[active] > s]
            if s > 0:
                done = ((log_t.detach()[active] < log_t_min) | ~inside[active]).all(-1)
                active = active[~done]
            if active.numel() == 0:
                break
            L = min(segment, int(cnt[active].max()) - s)
            ar = s + torch.arange(L, device=device)
            mask = ar[None, :] < cnt[active][:, None]                       # [na,L]
            gid = pair_gid[torch.where(mask, st[active][:, None] + ar[None, :], 0)]
            m2d = flat_m2d[gid]
            op = torch.where(mask, flat_op[gid], torch.zeros((), dtype=dtype))
            alpha = _tile_alpha(m2d[..., 0], m2d[..., 1], flat_con[gid], op,
                                cols[active], rows[active])                  # [na,P,L]
            log_one_minus = torch.log1p(-alpha)
            log_t_incl = log_t[active][:, :, None] + torch.cumsum(log_one_minus, -1)
            t_excl = torch.exp(log_t_incl - log_one_minus)
            w = alpha * t_excl * (log_t_incl.detach() >= log_t_min)
            acc = acc.index_add(0, active, torch.bmm(w, flat_val[gid]))
            acc_alpha = acc_alpha.index_add(0, active, w.sum(-1))
            log_t = log_t.index_add(0, active, log_one_minus.sum(-1))
        outputs.append(torch.cat([acc, acc_alpha[..., None]], -1))
        out_tiles.append(tid)

    canvas = values.new_zeros(M * tiles, P, C + 1)
    if outputs:
        canvas = canvas.index_copy(0, torch.cat(out_tiles), torch.cat(outputs))
    canvas = canvas.reshape(M, nty, ntx, T, T, C + 1)
    canvas = canvas.permute(0, 1, 3, 2, 4, 5).reshape(M, nty * T, ntx * T, C + 1)
    canvas = canvas[:, :height, :width]
    return canvas[..., :C], canvas[..., C]
