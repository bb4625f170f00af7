"""EWA projection of 3D Gaussians into OpenCV pinhole cameras (shared by all CPU paths).

Convention: world-to-camera ``w2c`` 4x4 (x_cam = R x_world + t), OpenCV axes (x right,
y down, z forward), intrinsics K in pixels, pixel index (ix, iy) has its centre at
(ix + 0.5, iy + 0.5). Quaternions are (w, x, y, z).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

ALPHA_THRESHOLD = 1.0 / 255.0   # splats below this alpha are skipped (3DGS / gsplat)
MAX_ALPHA = 0.99                # alpha cap (3DGS / gsplat)
# Largest Mahalanobis radius at which alpha can still reach ALPHA_THRESHOLD: alpha is
# min(0.99, o exp(-0.5 k^2)), and the cap only binds near the centre, so at the edge it is the
# raw opacity that counts: 1 * exp(-0.5 k^2) = 1/255  ->  k = sqrt(2 ln 255) ~= 3.33
MAX_EXTENT_SIGMA = math.sqrt(2.0 * math.log(1.0 / ALPHA_THRESHOLD))


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Unit-normalised (w, x, y, z) quaternions [..., 4] -> rotation matrices [..., 3, 3]."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T, [..., 3, 3]."""
    rot = quat_to_rotmat(quats)
    m = rot * scales.unsqueeze(-2)  # R @ diag(s)
    return m @ m.transpose(-1, -2)


@dataclass
class Projected:
    """Per (batch, view, Gaussian) screen-space quantities; leading dims [B, V, N]."""
    means2d: torch.Tensor     # [B,V,N,2] pixel coordinates (continuous, K's frame)
    conics: torch.Tensor      # [B,V,N,3] inverse 2D covariance (a, b, c) of [[a,b],[b,c]]
    depths: torch.Tensor      # [B,V,N]   camera-space z of the mean
    radii: torch.Tensor       # [B,V,N]   conservative support radius in pixels (no grad)
    normals: torch.Tensor     # [B,V,N,3] camera-space normal, facing the camera
    valid: torch.Tensor       # [B,V,N]   bool: in front of near plane, opaque enough, on screen


def project_gaussians(means, quats, scales, opacities, K, w2c, width: int, height: int,
                      eps2d: float = 0.3, near: float = 0.01, min_opacity: float = 0.005
                      ) -> Projected:
    """Project Gaussians [B,N,...] into cameras K [B,V,3,3], w2c [B,V,4,4].

    2D covariance: J W Sigma W^T J^T + eps2d * I (EWA splatting with the 3DGS low-pass
    dilation), J the Jacobian of the perspective map at the mean; x/z and y/z are clamped
    to a margin around the frustum before J like 3DGS/gsplat (stabilises off-screen splats).
    The support radius is opacity aware: beyond sqrt(2 ln(255 o)) sigma, alpha < 1/255 and
    the splat is skipped anyway, so tile binning with that radius is lossless.
    """
    R = w2c[..., :3, :3]                                     # [B,V,3,3]
    t = w2c[..., :3, 3]                                      # [B,V,3]
    p_cam = torch.einsum("bvij,bnj->bvni", R, means) + t[:, :, None, :]
    x, y, z = p_cam.unbind(-1)
    fx = K[..., 0, 0][..., None]
    fy = K[..., 1, 1][..., None]
    cx = K[..., 0, 2][..., None]
    cy = K[..., 1, 2][..., None]

    z_safe = z.clamp_min(near)
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z_safe * torch.minimum(torch.maximum(x / z_safe, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(y / z_safe, -lim_y_neg), lim_y_pos)

    zeros = torch.zeros_like(z_safe)
    J = torch.stack([
        fx / z_safe, zeros, -fx * tx / (z_safe * z_safe),
        zeros, fy / z_safe, -fy * ty / (z_safe * z_safe),
    ], dim=-1).reshape(z.shape + (2, 3))                     # [B,V,N,2,3]

    cov_world = covariance_3d(quats, scales)                 # [B,N,3,3]
    cov_cam = R[:, :, None] @ cov_world[:, None] @ R[:, :, None].transpose(-1, -2)
    cov2d = J @ cov_cam @ J.transpose(-1, -2)                # [B,V,N,2,2]
    a = cov2d[..., 0, 0] + eps2d
    b = cov2d[..., 0, 1]
    c = cov2d[..., 1, 1] + eps2d
    det = (a * c - b * b).clamp_min(1e-12)
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)

    means2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam_max = mid + (mid * mid - det).clamp_min(0.1).sqrt()
        # the raw opacity, not the 0.99-capped one: o > 0.99 reaches 1/255 slightly farther
        opac = opacities[:, None, :].expand_as(z)
        extent = (2.0 * torch.log((opac / ALPHA_THRESHOLD).clamp_min(1.0))).sqrt()
        radii = extent * lam_max.sqrt()
        u, v = means2d[..., 0], means2d[..., 1]
        on_screen = (u + radii > 0) & (u - radii < width) & (v + radii > 0) & (v - radii < height)
        valid = (z > near) & (opac >= min_opacity) & (radii > 0) & on_screen

    # Gaussian normal: axis of the smallest scale, in camera space, flipped to face the camera.
    rot = quat_to_rotmat(quats)                              # [B,N,3,3], columns = local axes
    idx = scales.argmin(dim=-1)                              # [B,N]
    n_world = torch.gather(rot, -1, idx[..., None, None].expand(rot.shape[:-1] + (1,))).squeeze(-1)
    n_cam = torch.einsum("bvij,bnj->bvni", R, n_world)
    facing = (n_cam * p_cam).sum(-1, keepdim=True) > 0
    n_cam = torch.where(facing, -n_cam, n_cam)

    return Projected(means2d, conics, z, radii, n_cam, valid)


def camera_centers(w2c: torch.Tensor) -> torch.Tensor:
    """World-space camera centres -R^T t, [..., 3]."""
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t).squeeze(-1)


def splat_alpha(d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor) -> torch.Tensor:
    """alpha = min(0.99, o exp(-0.5 d^T Sigma^-1 d)), zeroed below 1/255 (and for power > 0).

    d [..., 2] = mean2d - pixel centre; conics [..., 3]; opacities broadcastable.
    """
    dx, dy = d[..., 0], d[..., 1]
    power = -0.5 * (conics[..., 0] * dx * dx + conics[..., 2] * dy * dy) - conics[..., 1] * dx * dy
    alpha = (opacities * torch.exp(power)).clamp(max=MAX_ALPHA)
    keep = (power <= 0) & (alpha >= ALPHA_THRESHOLD)
    return torch.where(keep, alpha, torch.zeros_like(alpha))
