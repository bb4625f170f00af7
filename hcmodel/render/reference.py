"""Brute-force dense compositor: every splat against every pixel, one global depth sort.

Slow and memory hungry (pixels x Gaussians); exists only as ground truth for the tile
rasterizer's tests and benchmark. Blending uses an explicit cumulative product.
"""
from __future__ import annotations

import torch

from .cpu import TRANSMITTANCE_MIN
from .projection import splat_alpha


def rasterize_dense(means2d, conics, opacities, depths, radii, valid, values,
                    width: int, height: int, pixel_chunk: int | None = None):
    """Same contract as ``rasterize_tiles``: values [M,N,C] -> ([M,H,W,C], [M,H,W])."""
    M, N, C = values.shape
    ys, xs = torch.meshgrid(torch.arange(height, dtype=values.dtype, device=values.device),
                            torch.arange(width, dtype=values.dtype, device=values.device),
                            indexing="ij")
    pixels = torch.stack([xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5], -1)   # [P,2]
    pixel_chunk = pixel_chunk or pixels.shape[0]
    images, alphas = [], []
    for m in range(M):
        idx = valid[m].nonzero(as_tuple=True)[0]
        idx = idx[torch.sort(depths[m, idx], stable=True).indices]
        img_parts, a_parts = [], []
        for p0 in range(0, pixels.shape[0], pixel_chunk):
            pix = pixels[p0:p0 + pixel_chunk]
            d = means2d[m, idx][None, :, :] - pix[:, None, :]                # [P,N,2]
            alpha = splat_alpha(d, conics[m, idx][None], opacities[m, idx][None])
            trans = torch.cumprod(1.0 - alpha, dim=-1)
            t_excl = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], -1)
            w = alpha * t_excl * (trans.detach() >= TRANSMITTANCE_MIN)
            img_parts.append(w @ values[m, idx])
            a_parts.append(w.sum(-1))
        images.append(torch.cat(img_parts).reshape(height, width, C))
        alphas.append(torch.cat(a_parts).reshape(height, width))
    return torch.stack(images), torch.stack(alphas)
