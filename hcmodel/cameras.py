"""Camera helpers for hcmodel, in the project's OpenCV convention.

Convention (whole project): camera axes x right, y down, z forward; extrinsics are the
world-to-camera matrix ``w2c`` 4x4 with x_cam = R x_world + t; intrinsics ``K`` 3x3 in
pixels; pixel index (ix, iy) has its centre at (ix + 0.5, iy + 0.5) in K's frame; depth is
camera-space z; world +Y is up (so a level camera's image "down" is world -Y).
"""
from __future__ import annotations

import torch


def look_at_w2c(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), dtype=torch.float32) -> torch.Tensor:
    """World-to-camera 4x4 of an OpenCV camera at ``eye`` looking at ``target`` (world +Y up)."""
    eye = torch.as_tensor(eye, dtype=dtype)
    target = torch.as_tensor(target, dtype=dtype)
    up = torch.as_tensor(up, dtype=dtype)
    fwd = target - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, up)        # z x up -> x (right) for a y-down camera
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    R = torch.stack([right, down, fwd])         # rows: camera axes in world coordinates
    w2c = torch.eye(4, dtype=dtype)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def intrinsics(focal: float, width: int, height: int, dtype=torch.float32) -> torch.Tensor:
    """Pinhole K with the principal point at the image centre (width/2, height/2)."""
    return torch.tensor([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]],
                        dtype=dtype)


def pixel_centers(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel centres [H, W, 3] = (ix + 0.5, iy + 0.5, 1)."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype, device=device) + 0.5,
                            torch.arange(width, dtype=dtype, device=device) + 0.5, indexing="ij")
    return torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)


def pixel_rays(K: torch.Tensor, w2c: torch.Tensor, height: int, width: int):
    """World-space ray origins and unit directions through every pixel centre.

    K [..., 3, 3], w2c [..., 4, 4] -> origins [..., H, W, 3], dirs [..., H, W, 3].
    """
    pix = pixel_centers(height, width, K.dtype, K.device)                   # [H,W,3]
    cam_dirs = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(K), pix)
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    world_dirs = torch.einsum("...ji,...hwj->...hwi", R, cam_dirs)          # R^T d
    world_dirs = world_dirs / world_dirs.norm(dim=-1, keepdim=True)
    origin = -torch.einsum("...ji,...j->...i", R, t)                        # -R^T t
    origins = origin[..., None, None, :].expand_as(world_dirs)
    return origins, world_dirs


def plucker_embedding(K: torch.Tensor, w2c: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Plücker ray embedding (o x d, d) per pixel, channels first: [..., 6, H, W]."""
    origins, dirs = pixel_rays(K, w2c, height, width)
    moment = torch.linalg.cross(origins, dirs, dim=-1)
    return torch.cat([moment, dirs], dim=-1).movedim(-1, -3)


def unproject_depth(depth: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor) -> torch.Tensor:
    """World points of pixel centres at camera-space depth z.

    depth [..., H, W], K [..., 3, 3], w2c [..., 4, 4] -> [..., H, W, 3] with
    x_world = R^T (K^-1 [ix + 0.5, iy + 0.5, 1]^T * z - t), i.e. c2w applied to the
    back-projected pixel. (The paper writes R^T K^-1 D - t; this is the consistent form.)
    """
    H, W = depth.shape[-2:]
    pix = pixel_centers(H, W, depth.dtype, depth.device)
    cam = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(K), pix) * depth[..., None]
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    return torch.einsum("...ji,...hwj->...hwi", R, cam - t[..., None, None, :])


def project_points(points: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor):
    """World points [..., P, 3] -> (pixel coordinates [..., P, 2] in K's frame, depth [..., P])."""
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    cam = torch.einsum("...ij,...pj->...pi", R, points) + t[..., None, :]
    uvw = torch.einsum("...ij,...pj->...pi", K, cam)
    return uvw[..., :2] / uvw[..., 2:3], cam[..., 2]
