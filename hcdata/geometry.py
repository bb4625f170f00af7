"""The project's one camera convention and the transforms built on it.

World: +Y up, metres-free "normalized units" (scans live in [-1, 1]^3).
Camera (OpenCV): x right, y down, z forward. Extrinsics are world-to-camera 4×4 ``w2c``
(x_cam = R x_world + t). Intrinsics ``K`` are 3×3 in pixels; pixel (ix, iy) covers
[ix, ix+1) × [iy, iy+1), so its centre is (ix + 0.5, iy + 0.5). Depth is camera-space z.

Everything that needs pyrender's OpenGL convention goes through :func:`opencv_to_opengl_pose`
and :func:`intrinsics_to_gl_projection`; nothing else in the project flips axes.
"""
from __future__ import annotations

import numpy as np

# Flip y and z: OpenCV camera axes (x right, y down, z forward) <-> OpenGL (x right, y up, z back).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics(fov_y_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    fy = 0.5 * height / np.tan(np.radians(fov_y_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera (OpenCV) for a camera at ``eye`` looking at ``target`` with world ``up``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # OpenCV: x = forward × up points right when y is down
    if np.linalg.norm(x) < 1e-8:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 rigid transform (rotation + translation)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def camera_center(w2c: np.ndarray) -> np.ndarray:
    return -w2c[:3, :3].T @ w2c[:3, 3]


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4×4 affine transform to N×3 points."""
    return pts @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, w2c: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World N×3 -> (pixel coordinates N×2 in K's continuous frame, camera depth N)."""
    cam = transform_points(w2c, pts)
    z = cam[:, 2]
    uv = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    return uv, z


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """H×W×3 camera-space directions with z = 1 through every pixel centre."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    return pix @ np.linalg.inv(K).T


def unproject_depth(K: np.ndarray, w2c: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Depth map (camera z, 0 = background) -> H×W×3 world points (NaN where depth == 0)."""
    h, w = depth.shape
    cam = pixel_rays(K, w, h) * depth[..., None]
    world = transform_points(invert_rigid(w2c), cam.reshape(-1, 3)).reshape(h, w, 3)
    world[depth <= 0] = np.nan
    return world


def opencv_to_opengl_pose(w2c: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera -> pyrender camera pose (OpenGL camera-to-world)."""
    return invert_rigid(w2c) @ _CV_TO_GL


def intrinsics_to_gl_projection(K: np.ndarray, width: int, height: int, znear: float,
                                zfar: float) -> np.ndarray:
    """OpenGL projection matrix equivalent to K (image row 0 at the top, as OpenCV)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[1, 1] = 2.0 * fy / height
    P[0, 2] = 1.0 - 2.0 * cx / width
    P[1, 2] = 2.0 * cy / height - 1.0
    P[2, 2] = -(zfar + znear) / (zfar - znear)
    P[2, 3] = -2.0 * zfar * znear / (zfar - znear)
    P[3, 2] = -1.0
    return P


def is_rotation(R: np.ndarray, tol: float = 1e-4) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """F areas of the triangles ``vertices[faces]``."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def sample_triangles(vertices: np.ndarray, faces: np.ndarray, n: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform over the surface by area: (triangle index n, barycentric weights
    n×3); the points are ``einsum("nk,nkd->nd", w, vertices[faces][idx])``. Draws the triangles,
    then the two uniforms, from ``rng`` in that order."""
    area = triangle_areas(vertices, faces)
    idx = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random((2, n))
    s = np.sqrt(r1)
    return idx, np.stack([1 - s, s * (1 - r2), s * r2], 1)
