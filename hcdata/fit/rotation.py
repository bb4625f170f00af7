"""Axis-angle -> rotation matrices in torch (differentiable at zero)."""
from __future__ import annotations


def rodrigues(aa):
    """N×3 axis-angle -> N×3×3; the small-angle branch keeps the gradient finite at 0."""
    import torch

    theta2 = (aa * aa).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-16)
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / (theta2 + 1e-16))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype).expand_as(K)
    return eye + a[..., None] * K + b[..., None] * (K @ K)
