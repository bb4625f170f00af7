"""Per-pixel surface attributes from a face-id image, on the CPU, exactly.

For every foreground pixel the ray through its centre is intersected with the plane of the
triangle the GPU found there; barycentric coordinates of that hit then interpolate normals,
colours and texture coordinates. Depth therefore is the exact ray/triangle distance (not a
24-bit depth-buffer value) and all passes agree pixel for pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hcdata import geometry


@dataclass
class Surface:
    """A triangle mesh in normalized world units plus what we shade it with."""

    vertices: np.ndarray  # V×3 float64
    faces: np.ndarray  # F×3 int64
    vertex_normals: np.ndarray  # V×3 unit
    vertex_colors: np.ndarray | None = None  # V×3 uint8
    uv: np.ndarray | None = None  # V×2 (OBJ convention: v up)
    texture: np.ndarray | None = None  # H×W×3 uint8
    vertex_labels: np.ndarray | None = None  # V uint8 class ids
    welded_faces: np.ndarray | None = None  # faces over position-unique vertices (see weld)

    def __post_init__(self):
        # Per-face tables so that each pixel needs one gather per attribute (the hot path).
        tri = self.vertices[self.faces]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        n = np.cross(e1, e2)
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        det = d11 * d22 - d12 * d12
        det = np.where(np.abs(det) < 1e-30, 1e-30, det)[:, None]
        # Dual basis: for q = p - v0 in the triangle's plane, b1 = q·a1 and b2 = q·a2.
        a1 = (d22[:, None] * e1 - d12[:, None] * e2) / det
        a2 = (d11[:, None] * e2 - d12[:, None] * e1) / det
        offset = (self.face_normals * v0).sum(1, keepdims=True)  # plane: n·x = offset
        self._plane = np.concatenate([self.face_normals, v0, a1, a2, offset], axis=1).astype(np.float32)
        self._corner_normals = self.vertex_normals[self.faces].astype(np.float32)  # F×3×3

    @classmethod
    def from_arrays(cls, vertices, faces, **kw) -> "Surface":
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        welded = weld(vertices, faces)
        return cls(vertices, faces, vertex_normals(vertices, faces, welded), welded_faces=welded, **kw)


def weld(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces re-indexed so that vertices at the same position share one index (textured
    meshes split vertices along UV seams; geometry should not see those seams)."""
    _, inverse = np.unique(vertices, axis=0, return_inverse=True)
    return inverse.reshape(-1)[faces]


def is_closed(faces: np.ndarray) -> bool:
    """Every edge shared by exactly two faces with opposite directions (on welded faces)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    directed = e[:, 0] * n + e[:, 1]
    if len(np.unique(directed)) != len(directed):
        return False  # a directed edge used twice: inconsistent winding or non-manifold
    undirected = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    _, counts = np.unique(undirected, return_counts=True)
    return bool((counts == 2).all())


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, welded: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted vertex normals over the welded mesh (unit; zero for isolated vertices)."""
    welded = weld(vertices, faces) if welded is None else welded
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    vn = np.zeros((int(welded.max()) + 1, 3))
    for k in range(3):
        np.add.at(vn, welded[:, k], fn)
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.divide(vn, length, out=np.zeros_like(vn), where=length > 0)
    # back to the original (unwelded) vertex indices
    out = np.zeros_like(vertices)
    out[faces.reshape(-1)] = vn[welded.reshape(-1)]
    return out


@dataclass
class Hits:
    """Ray hits of the foreground pixels of one view (flat arrays over those pixels)."""

    mask: np.ndarray  # H×W bool
    face: np.ndarray  # N
    bary: np.ndarray  # N×3
    points: np.ndarray  # N×3 world
    depth: np.ndarray  # N camera z
    view_dirs: np.ndarray  # N×3 world, camera -> point, unit


def intersect(surface: Surface, face_ids: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> Hits:
    """Hits of every foreground pixel. float32 throughout (the hot path); vertices live in
    [-1, 1]^3 so that is ~1e-7 relative, far below the stored 1e-4 depth resolution."""
    mask = face_ids >= 0
    flat = np.flatnonzero(mask)
    f = face_ids.ravel()[flat]
    w = mask.shape[1]
    M = (w2c[:3, :3].T @ np.linalg.inv(K)).astype(np.float32)  # pixel (u, v, 1) -> world dir, cam z 1
    u = (flat % w).astype(np.float32) + 0.5
    v = (flat // w).astype(np.float32) + 0.5
    d = np.outer(u, M[:, 0])
    d += np.outer(v, M[:, 1])
    d += M[:, 2]
    C = geometry.camera_center(w2c).astype(np.float32)
    pl = surface._plane[f]
    n, v0, a1, a2 = pl[:, 0:3], pl[:, 3:6], pl[:, 6:9], pl[:, 9:12]
    denom = np.einsum("ij,ij->i", d, n)
    denom[np.abs(denom) < 1e-20] = 1e-20  # grazing: the GPU still saw it
    t = (pl[:, 12] - n @ C) / denom
    q = d * t[:, None]
    q += C
    q -= v0  # hit point relative to v0
    bary = np.empty((len(f), 3), np.float32)
    bary[:, 1] = np.einsum("ij,ij->i", q, a1)
    bary[:, 2] = np.einsum("ij,ij->i", q, a2)
    bary[:, 0] = 1.0 - bary[:, 1] - bary[:, 2]
    np.clip(bary, 0.0, 1.0, out=bary)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    q += v0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return Hits(mask, f, bary, q, t, d)


def _interp(values: np.ndarray, faces: np.ndarray, hits: Hits) -> np.ndarray:
    corner = values[faces[hits.face]].astype(np.float32)  # N×3×C
    b = hits.bary
    return b[:, 0:1] * corner[:, 0] + b[:, 1:2] * corner[:, 1] + b[:, 2:3] * corner[:, 2]


def scatter(hits: Hits, values: np.ndarray, fill=0, dtype=None) -> np.ndarray:
    """Flat per-hit values -> H×W[×C] image."""
    h, w = hits.mask.shape
    shape = (h, w) + values.shape[1:]
    out = np.full(shape, fill, dtype=dtype or values.dtype)
    out[hits.mask] = values
    return out


def normals(surface: Surface, hits: Hits) -> np.ndarray:
    """Interpolated unit normals facing the camera (world space)."""
    b = hits.bary
    cn = surface._corner_normals[hits.face]
    n = b[:, 0:1] * cn[:, 0] + b[:, 1:2] * cn[:, 1] + b[:, 2:3] * cn[:, 2]
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-6, n / np.maximum(length, 1e-20), surface.face_normals[hits.face])
    # Seen from behind (open or double-sided meshes): show the side that faces the camera.
    flip = np.einsum("ij,ij->i", n, hits.view_dirs) > 0
    n[flip] *= -1
    return n


def albedo(surface: Surface, hits: Hits) -> np.ndarray:
    """N×3 uint8 unlit colour: bilinear texture lookup, or interpolated vertex colours."""
    if surface.texture is not None and surface.uv is not None:
        uv = _interp(surface.uv, surface.faces, hits)
        th, tw = surface.texture.shape[:2]
        # OBJ/GL uv: origin at the bottom-left, texel centres at (i + 0.5) / size.
        map_x = (uv[:, 0] % 1.0) * tw - 0.5
        map_y = (1.0 - uv[:, 1] % 1.0) * th - 0.5
        # cv2.remap wants maps below 32767 rows: lay the N lookups out as rows of 1024.
        n = len(map_x)
        rows = -(-n // 1024)
        mx = np.zeros(rows * 1024, np.float32)
        my = np.zeros(rows * 1024, np.float32)
        mx[:n], my[:n] = map_x, map_y
        sampled = cv2.remap(surface.texture, mx.reshape(rows, 1024), my.reshape(rows, 1024),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return sampled.reshape(-1, 3)[:n]
    if surface.vertex_colors is not None:
        return np.clip(np.round(_interp(surface.vertex_colors, surface.faces, hits)), 0, 255).astype(np.uint8)
    return np.full((len(hits.face), 3), 180, np.uint8)


def labels(surface: Surface, hits: Hits) -> np.ndarray:
    """N uint8 class ids: the label of the triangle corner nearest the hit (never blended)."""
    corner = np.argmax(hits.bary, axis=1)
    vid = surface.faces[hits.face, corner]
    return surface.vertex_labels[vid]


def headlight(rgb: np.ndarray, n: np.ndarray, hits: Hits) -> np.ndarray:
    """Simple Lambert shading with a light at the camera, for a look at the geometry."""
    lam = np.clip(-np.einsum("ij,ij->i", n, hits.view_dirs), 0.0, 1.0)
    return np.clip(rgb * (0.35 + 0.65 * lam)[:, None], 0, 255).astype(np.uint8)
