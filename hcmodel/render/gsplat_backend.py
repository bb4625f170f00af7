"""CUDA backend through gsplat.rasterization (gsplat >= 1.4, tested API of 1.5).

gsplat cannot take SH and extra feature channels in one call, so SH is evaluated to RGB per
view by the caller and passed as N-D colours ([C, N, D], sh_degree=None) together with the
camera-space normals and the semantic features; render_mode "RGB+ED" appends gsplat's
expected depth as the last channel.
"""
from __future__ import annotations

import torch

from .projection import project_gaussians


def rasterize_gsplat(means, quats, scales, opacities, rgb_views, features, K, w2c,
                     width: int, height: int, near: float = 0.01, eps2d: float = 0.3,
                     min_opacity: float = 0.005, tile_size: int = 16):
    from gsplat import rasterization

    B, N = means.shape[:2]
    V = w2c.shape[1]
    F = 0 if features is None else features.shape[-1]
    # camera-space normals (same definition as the torch backend), computed in torch
    normals = project_gaussians(means, quats, scales, opacities, K, w2c, width, height,
                                eps2d=eps2d, near=near, min_opacity=min_opacity).normals
    outs = {"rgb": [], "alpha": [], "depth": [], "normal": [], "features": []}
    for b in range(B):
        keep = opacities[b] >= min_opacity
        parts = [rgb_views[b][:, keep], normals[b][:, keep]]
        if features is not None:
            parts.append(features[b][keep][None].expand(V, -1, -1))
        colors = torch.cat(parts, -1).float().contiguous()                  # [V,n,3+3+F]
        render, alpha, _ = rasterization(
            means=means[b][keep].float().contiguous(),
            quats=quats[b][keep].float().contiguous(),
            scales=scales[b][keep].float().contiguous(),
            opacities=opacities[b][keep].float().contiguous(),
            colors=colors,
            viewmats=w2c[b].float().contiguous(),
            Ks=K[b].float().contiguous(),
            width=width, height=height,
            near_plane=near, eps2d=eps2d, sh_degree=None,
            packed=False, tile_size=tile_size, backgrounds=None,
            render_mode="RGB+ED", rasterize_mode="classic",
            channel_chunk=max(32, colors.shape[-1] + 1),
        )                                                                   # [V,H,W,D+1], [V,H,W,1]
        render = render.permute(0, 3, 1, 2)
        outs["rgb"].append(render[:, 0:3])
        outs["normal"].append(render[:, 3:6])
        if features is not None:
            outs["features"].append(render[:, 6:6 + F])
        outs["depth"].append(render[:, -1:])
        outs["alpha"].append(alpha.permute(0, 3, 1, 2))
    result = {k: torch.stack(v) for k, v in outs.items() if v}
    return result
