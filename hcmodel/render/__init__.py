"""Differentiable semantic Gaussian rasterizer with a pure-torch CPU backend and gsplat on CUDA.

Camera convention (whole project): OpenCV axes (x right, y down, z forward), world-to-camera
``w2c`` [B,V,4,4] with x_cam = R x_world + t, intrinsics ``K`` [B,V,3,3] in pixels, pixel
(ix, iy) centred at (ix + 0.5, iy + 0.5). Quaternions (w, x, y, z). See docs/model.md.
"""
from __future__ import annotations

import math

import torch

from .cpu import rasterize_tiles
from .projection import camera_centers, project_gaussians, quat_to_rotmat
from .reference import rasterize_dense
from .sh import eval_sh, num_sh_bases, rgb_to_sh0

__all__ = ["rasterize", "eval_sh", "num_sh_bases", "rgb_to_sh0", "quat_to_rotmat",
           "gsplat_available", "view_colors"]


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def view_colors(means, colors, w2c, sh_degree: int | None):
    """Per-view RGB [B,V,N,3]. ``colors`` is SH [B,N,K,3] (evaluated along the camera->Gaussian
    direction in world space) or plain RGB [B,N,3] (view independent)."""
    V = w2c.shape[1]
    if colors.dim() == 3:
        return colors[:, None].expand(-1, V, -1, -1)
    if sh_degree is None:
        sh_degree = int(math.isqrt(colors.shape[-2])) - 1
    dirs = means[:, None] - camera_centers(w2c)[:, :, None]
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return eval_sh(sh_degree, colors[:, None], dirs)


def _background(background, B, V, ref):
    if background is None:
        return None
    bg = torch.as_tensor(background, dtype=ref.dtype, device=ref.device)
    if bg.dim() == 0:
        bg = bg.expand(3)
    return bg.expand(B, V, 3)


def rasterize(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
              opacities: torch.Tensor, colors: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor,
              width: int, height: int, features: torch.Tensor | None = None,
              sh_degree: int | None = None, background=None, backend: str = "auto",
              near: float = 0.01, eps2d: float = 0.3, min_opacity: float = 0.005,
              tile_size: int = 16, chunk_elems: int = 1 << 22) -> dict[str, torch.Tensor]:
    """Render B scenes of N Gaussians into V views each.

    means [B,N,3], quats [B,N,4] (wxyz), scales [B,N,3], opacities [B,N] in [0,1],
    colors = SH coefficients [B,N,(d+1)^2,3] or RGB [B,N,3], features [B,N,F] (optional),
    K [B,V,3,3], w2c [B,V,4,4]. Splats with opacity < min_opacity are dropped.

    Returns rgb [B,V,3,H,W] (background composited with 1 - alpha), alpha [B,V,1,H,W],
    depth [B,V,1,H,W] (expected camera-z: sum w z / alpha, 0 where empty), normal [B,V,3,H,W]
    (camera-space normals blended with the same weights, not re-normalised), and
    features [B,V,F,H,W] when given (same weights as colour, no background).
    backend: "auto" (gsplat if CUDA tensors and gsplat importable, else "torch"), "torch",
    "gsplat", or "dense" (brute-force reference, tests only).
    """
    if backend == "auto":
        backend = "gsplat" if (means.is_cuda and gsplat_available()) else "torch"
    B, N = means.shape[:2]
    V = w2c.shape[1]
    F = 0 if features is None else features.shape[-1]
    rgb_views = view_colors(means, colors, w2c, sh_degree)                  # [B,V,N,3]

    if backend == "gsplat":
        from .gsplat_backend import rasterize_gsplat
        out = rasterize_gsplat(means, quats, scales, opacities, rgb_views, features, K, w2c,
                               width, height, near=near, eps2d=eps2d, min_opacity=min_opacity,
                               tile_size=tile_size)
    elif backend in ("torch", "dense"):
        proj = project_gaussians(means, quats, scales, opacities, K, w2c, width, height,
                                 eps2d=eps2d, near=near, min_opacity=min_opacity)
        parts = [rgb_views, proj.depths[..., None], proj.normals]
        if features is not None:
            parts.append(features[:, None].expand(-1, V, -1, -1))
        values = torch.cat(parts, -1).reshape(B * V, N, -1)
        opac = opacities[:, None].expand(-1, V, -1).reshape(B * V, N)
        args = (proj.means2d.reshape(B * V, N, 2), proj.conics.reshape(B * V, N, 3), opac,
                proj.depths.reshape(B * V, N), proj.radii.reshape(B * V, N),
                proj.valid.reshape(B * V, N), values, width, height)
        if backend == "torch":
            img, alpha = rasterize_tiles(*args, tile_size=tile_size, chunk_elems=chunk_elems)
        else:
            img, alpha = rasterize_dense(*args)
        img = img.reshape(B, V, height, width, -1).permute(0, 1, 4, 2, 3)
        alpha = alpha.reshape(B, V, 1, height, width)
        out = {"rgb": img[:, :, 0:3], "alpha": alpha,
               "depth": img[:, :, 3:4] / alpha.clamp_min(1e-10), "normal": img[:, :, 4:7]}
        if features is not None:
            out["features"] = img[:, :, 7:7 + F]
    else:
        raise ValueError(f"unknown rasterizer backend {backend!r} (auto|torch|gsplat|dense)")

    bg = _background(background, B, V, out["rgb"])
    if bg is not None:
        out["rgb"] = out["rgb"] + (1.0 - out["alpha"]) * bg[..., None, None]
    return out
