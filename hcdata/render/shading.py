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
        # Per-face tables, so that each pixel needs one gather per attribute (the hot path) and
        # each view only a few matrix products over the faces (see view_table).
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        # 22×F, rows: V_j × V_k (corners i, j, k cyclic; 3 per corner), V_j − V_k (likewise),
        # n, n·V_0: what every view's per-face coefficients are one matrix product of (view_table)
        nxt, prv = tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]
        self._face_terms = np.concatenate([np.cross(nxt, prv).reshape(-1, 9), (nxt - prv).reshape(-1, 9), n,
                                           (n * tri[:, 0]).sum(1, keepdims=True)], axis=1).T.copy()
        # 9×F, one row per (corner, axis): gathers along axis 1 are the fast numpy path
        self._corner_normals = np.ascontiguousarray(self.vertex_normals[self.faces].reshape(-1, 9).T, np.float32)
        self._corner_labels = None if self.vertex_labels is None else self.vertex_labels[self.faces]
        self._corner_tables: dict[str, np.ndarray] = {}  # see _interp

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


class Hits:
    """Ray hits of the foreground pixels of one view (flat arrays over those pixels)."""

    def __init__(self, mask, flat, face, bary, depth, uv1, M, C):
        self.mask = mask  # H×W bool
        self.flat = flat  # N flat (row-major) indices of those pixels
        self.face = face  # N triangle ids
        self.bary = bary  # N×3 barycentrics of the hit, clipped into the triangle
        self.depth = depth  # N camera z
        # 3×N pixel centres (u, v, 1); M: pixel -> world direction with camera z 1; C: centre
        self._uv1, self._M, self._C = uv1, M, C

    def dot_rays(self, vectors: np.ndarray) -> np.ndarray:
        """N values vectors · rays without forming the rays: v·(M p) = (v M)·p."""
        q = (vectors @ self._M).T
        out = q[0] * self._uv1[0]
        out += q[1] * self._uv1[1]
        out += q[2]
        return out

    @property
    def rays(self) -> np.ndarray:
        """N×3 world directions camera -> point with camera z 1 (point = C + depth · ray)."""
        return (self._M @ self._uv1).T

    @property
    def view_dirs(self) -> np.ndarray:
        """N×3 unit world directions camera -> point."""
        d = self.rays
        return d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]

    @property
    def points(self) -> np.ndarray:
        """N×3 world hit points."""
        return self.rays * self.depth[:, None] + self._C


def view_table(surface: Surface, M: np.ndarray, C: np.ndarray, faces: np.ndarray | None = None) -> np.ndarray:
    """13×F float32 per-face coefficients of one view (of the faces ``faces``, or all).

    For the ray x = C + s·d through pixel p = (u, v, 1) (any pixel frame: intersect centres
    it on the image), d = M·p (camera z 1), and a triangle
    with corners a_i = V_i − C relative to the centre, Cramer's rule gives the hit's
    barycentrics b_i = e_i / e with e_i = (a_j × a_k)·d (i, j, k cyclic) and e = n·d (n the
    unnormalized face normal, = Σ_i a_j × a_k), and its depth s = (a_0·n) / e. Every e is
    linear in p: rows 3i, 3i+1, 3i+2 hold its coefficients of p's three entries (i = 0, 1, 2
    the corners, 3 for e); row 12 holds a_0·n. With a_j × a_k = V_j × V_k + C × (V_j − V_k)
    all of it is one float64 product of the surface's per-face terms, rounded once to float32.
    """
    terms = surface._face_terms if faces is None else np.take(surface._face_terms, faces, axis=1)
    Cx = np.array([[0.0, -C[2], C[1]], [C[2], 0.0, -C[0]], [-C[1], C[0], 0.0]])  # Cx @ y = C × y
    W = np.zeros((13, 22))
    for i in range(3):  # (x·(M p)) = (M^T x)·p; C × y = Cx y
        W[3 * i:3 * i + 3, 3 * i:3 * i + 3] = M.T
        W[3 * i:3 * i + 3, 9 + 3 * i:12 + 3 * i] = M.T @ Cx
    W[9:12, 18:21] = M.T
    W[12, 18:21] = -C
    W[12, 21] = 1.0
    return (W @ terms).astype(np.float32)


def intersect(surface: Surface, face_ids: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> Hits:
    """Hits of every foreground pixel on the triangle the id pass found there (view_table).
    float32 per pixel (the hot path) on float64 per-face coefficients: depth within ~1e-5 of a
    float64 reference, below the stored 1e-4 resolution (tests/test_shading_exact.py)."""
    mask = face_ids >= 0
    flat = np.flatnonzero(mask)
    f = face_ids.ravel()[flat]
    h, w = mask.shape
    # Pixel centres (u, v, 1) relative to the image centre (smaller numbers, less rounding),
    # and M: such a pixel -> world direction with camera z 1.
    centre = np.array([[1.0, 0.0, w // 2], [0.0, 1.0, h // 2], [0.0, 0.0, 1.0]])
    M = w2c[:3, :3].T @ np.linalg.inv(K) @ centre
    C = geometry.camera_center(w2c)
    uv1 = np.empty((3, len(flat)), np.float32)
    uv1[0] = flat % w
    uv1[1] = flat // w
    uv1[0] -= w // 2 - 0.5
    uv1[1] -= h // 2 - 0.5
    uv1[2] = 1.0
    n_faces = len(surface.faces)
    if n_faces > len(flat):  # a big mesh on few pixels: coefficients of the faces seen only
        seen = np.zeros(n_faces, bool)
        seen[f] = True
        used = np.flatnonzero(seen)
        local = np.empty(n_faces, np.int32)
        local[used] = np.arange(len(used), dtype=np.int32)
        g = np.take(view_table(surface, M, C, used), local[f], axis=1)
    else:
        g = np.take(view_table(surface, M, C), f, axis=1)
    e = g[0:12:3] * uv1[0]  # 4×N: e_0, e_1, e_2, e
    e += g[1:12:3] * uv1[1]
    e += g[2:12:3]
    e[3][np.abs(e[3]) < 1e-20] = 1e-20  # grazing: the GPU still saw it
    inv = np.float32(1.0) / e[3]
    depth = g[12] * inv
    bary = e[:3].T * inv[:, None]
    np.clip(bary, 0.0, 1.0, out=bary)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    return Hits(mask, flat, f, bary, depth, uv1, M.astype(np.float32), C.astype(np.float32))


def _interp(surface: Surface, key: str, values: np.ndarray, hits: Hits) -> np.ndarray:
    """N×C float32 barycentric blend of per-vertex ``values`` (V×C) at the hits."""
    table = surface._corner_tables.get(key)
    if table is None:  # (3·C)×F, corner-major rows, built once per surface and attribute
        table = np.ascontiguousarray(values[surface.faces].reshape(len(surface.faces), -1).T, np.float32)
        surface._corner_tables[key] = table
    c = len(table) // 3
    g = np.take(table, hits.face, axis=1)
    b = hits.bary.T
    out = g[0:c] * b[0]
    out += g[c:2 * c] * b[1]
    out += g[2 * c:] * b[2]
    return out.T


def scatter(hits: Hits, values: np.ndarray, fill=0, dtype=None) -> np.ndarray:
    """Flat per-hit values -> H×W[×C] image."""
    h, w = hits.mask.shape
    shape = (h, w) + values.shape[1:]
    out = np.full(shape, fill, dtype=dtype or values.dtype)
    out.reshape((h * w,) + values.shape[1:])[hits.flat] = values
    return out


def normals(surface: Surface, hits: Hits) -> np.ndarray:
    """Interpolated unit normals facing the camera (world space), N×3 float32."""
    b = hits.bary.T
    cn = np.take(surface._corner_normals, hits.face, axis=1)  # 9×N
    n = cn[0:3] * b[0]
    n += cn[3:6] * b[1]
    n += cn[6:9] * b[2]
    n = n.T
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    degenerate = length <= 1e-6
    n /= np.maximum(length, 1e-20)[:, None]
    if degenerate.any():  # corner normals that cancel: the face's own
        n[degenerate] = surface.face_normals[hits.face[degenerate]]
    # Seen from behind (open or double-sided meshes): show the side that faces the camera.
    n[hits.dot_rays(n) > 0] *= -1
    return n


def albedo(surface: Surface, hits: Hits) -> np.ndarray:
    """N×3 uint8 unlit colour: bilinear texture lookup, or interpolated vertex colours."""
    if surface.texture is not None and surface.uv is not None:
        uv = _interp(surface, "uv", surface.uv, hits)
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
        return np.clip(np.round(_interp(surface, "colors", surface.vertex_colors, hits)), 0, 255).astype(np.uint8)
    return np.full((len(hits.face), 3), 180, np.uint8)


def labels(surface: Surface, hits: Hits) -> np.ndarray:
    """N uint8 class ids: the label of the triangle corner nearest the hit (never blended)."""
    b = hits.bary
    second = b[:, 1] > b[:, 0]  # np.argmax(b, 1) (first of equal maxima), without its slow axis loop
    corner = second.astype(np.intp)
    corner[b[:, 2] > np.where(second, b[:, 1], b[:, 0])] = 2
    return surface._corner_labels[hits.face, corner]


def headlight(rgb: np.ndarray, n: np.ndarray, hits: Hits) -> np.ndarray:
    """Simple Lambert shading with a light at the camera, for a look at the geometry."""
    lam = np.clip(-np.einsum("ij,ij->i", n, hits.view_dirs), 0.0, 1.0)
    return np.clip(rgb * (0.35 + 0.65 * lam)[:, None], 0, 255).astype(np.uint8)
