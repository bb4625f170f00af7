"""Robust multi-view triangulation of 2D keypoints with known cameras.

    tri = triangulate(cameras, detections)      # detections[v]: Keypoints2D or None
    tri.points (K×3), tri.valid (K), tri.n_inliers (K), tri.swapped (views read left/right mirrored)

One bad view cannot pull a joint: every pair of views (and, for the second one, its left/right
mirrored reading) proposes a skeleton by confidence-weighted DLT; each other view then takes the
reading (as is / mirrored) that reprojects best, and votes with its confidence for the joints
that land within ``thresh`` pixels (RANSAC over views). The best proposal's inliers give the final
weighted DLT per joint. A skeleton's global mirror (every view swapped) is just as consistent,
so the labelling is fixed afterwards: the face (nose, eyes) lies in front of the shoulders'
left-to-right axis crossed with +Y (the subject's left at +x faces +z).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from .keypoints import COCO, FLIP


@dataclass
class Triangulation:
    points: np.ndarray  # K×3 world
    valid: np.ndarray  # K bool: seen by >= min_views inlier views
    n_inliers: np.ndarray  # K int
    reproj_px: np.ndarray  # K mean reprojection error over the inliers (px), nan if invalid
    swapped: list[bool] = field(default_factory=list)  # per view: read mirrored
    score: float = 0.0  # summed inlier confidence of the winning proposal
    mirrored: bool = False  # the labelling was flipped globally (face behind)


def _projections(cameras) -> np.ndarray:
    return np.stack([np.asarray(c.K, float) @ np.asarray(c.w2c, float)[:3] for c in cameras])


def dlt(P: np.ndarray, xy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted DLT for many joints at once: P n×3×4, xy n×K×2, w n×K -> K×3."""
    rows = np.concatenate([xy[..., :1] * P[:, None, 2] - P[:, None, 0],
                           xy[..., 1:] * P[:, None, 2] - P[:, None, 1]], axis=0)  # 2n×K×4
    ww = np.concatenate([w, w], axis=0)[..., None]
    A = np.transpose(rows * ww, (1, 0, 2))  # K×2n×4
    A = A / np.maximum(np.linalg.norm(A, axis=2, keepdims=True), 1e-12)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1]
    X = X[:, :3] / np.where(np.abs(X[:, 3:]) < 1e-12, 1e-12, X[:, 3:])
    return X


def project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P n×3×4, X K×3 -> (n×K×2 pixels, n×K depth)."""
    h = np.einsum("nij,kj->nki", P, np.concatenate([X, np.ones((len(X), 1))], 1))
    z = h[..., 2]
    return h[..., :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[..., None], z


def _reading(xy, conf, flip: bool):
    return (xy[list(FLIP)], conf[list(FLIP)]) if flip else (xy, conf)


def triangulate(cameras, detections, thresh: float | None = None, min_conf: float = 0.3,
                min_views: int = 2) -> Triangulation:
    """See the module doc. ``thresh`` defaults to 4 % of the image width in pixels."""
    n, K = len(cameras), len(COCO)
    P = _projections(cameras)
    thresh = 0.04 * cameras[0].width if thresh is None else thresh
    XY = np.zeros((2, n, K, 2))
    C = np.zeros((2, n, K))
    for v, d in enumerate(detections):
        if d is None:
            continue
        for h in (0, 1):
            xy, c = _reading(d.xy, d.conf, bool(h))
            XY[h, v], C[h, v] = xy, np.where(c >= min_conf, c, 0.0)
    seen = [v for v in range(n) if C[0, v].sum() > 0]
    best = None
    for i, j in combinations(seen, 2):
        for hj in (0, 1):
            X = dlt(P[[i, j]], np.stack([XY[0, i], XY[hj, j]]), np.stack([C[0, i], C[hj, j]]))
            uv, z = project(P, X)
            err = np.linalg.norm(uv[None] - XY, axis=-1)  # 2×n×K
            inl = (err < thresh) & (C > 0) & (z[None] > 0)
            votes = (inl * C).sum(-1)  # 2×n: each view's best reading
            h = np.argmax(votes, axis=0)
            score = votes[h, np.arange(n)].sum()
            if best is None or score > best[0]:
                best = (score, h, inl[h, np.arange(n)])
    if best is None:
        return Triangulation(np.zeros((K, 3)), np.zeros(K, bool), np.zeros(K, int), np.full(K, np.nan),
                             [False] * n)
    score, h, inl = best
    xy = XY[h, np.arange(n)]
    c = C[h, np.arange(n)] * inl
    X = dlt(P, xy, c)
    # one more round: inliers of the refined points, then the final solve
    uv, z = project(P, X)
    err = np.linalg.norm(uv - xy, axis=-1)
    inl = (err < thresh) & (C[h, np.arange(n)] > 0) & (z > 0)
    c = C[h, np.arange(n)] * inl
    X = dlt(P, xy, c)
    uv, _ = project(P, X)
    err = np.linalg.norm(uv - xy, axis=-1)
    n_in = inl.sum(0)
    valid = n_in >= min_views
    reproj = np.where(valid, (err * inl).sum(0) / np.maximum(n_in, 1), np.nan)
    tri = Triangulation(X, valid, n_in, reproj, [bool(x) for x in h], float(score))
    return fix_mirror(tri)


def fix_mirror(tri: Triangulation) -> Triangulation:
    """Swap left/right labels of the whole skeleton when the face lies behind the body."""
    idx = {n: k for k, n in enumerate(COCO)}
    need = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")
    if not all(tri.valid[idx[n]] for n in need):
        return tri
    face = [idx[n] for n in ("nose", "left_eye", "right_eye") if tri.valid[idx[n]]]
    if not face:
        return tri
    X = tri.points
    across = (X[idx["left_shoulder"]] - X[idx["right_shoulder"]]) + (X[idx["left_hip"]] - X[idx["right_hip"]])
    up = (X[idx["left_shoulder"]] + X[idx["right_shoulder"]] - X[idx["left_hip"]] - X[idx["right_hip"]]) / 2
    facing = np.cross(across, up)
    neck = (X[idx["left_shoulder"]] + X[idx["right_shoulder"]]) / 2
    if float(np.dot(X[face].mean(0) - neck, facing)) >= 0:
        return tri
    f = list(FLIP)
    return Triangulation(X[f], tri.valid[f], tri.n_inliers[f], tri.reproj_px[f],
                         [not s for s in tri.swapped], tri.score, mirrored=True)


def facing_yaw(tri: Triangulation) -> float | None:
    """The way the skeleton faces, degrees about +Y (0 = +z, 90 = +x); None without a torso."""
    idx = {n: k for k, n in enumerate(COCO)}
    need = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")
    if not all(tri.valid[idx[n]] for n in need):
        return None
    X = tri.points
    across = (X[idx["left_shoulder"]] - X[idx["right_shoulder"]]) + (X[idx["left_hip"]] - X[idx["right_hip"]])
    f = np.cross(across, [0.0, 1.0, 0.0])  # subject's left at +x facing +z
    if np.hypot(f[0], f[2]) < 1e-9:
        return None
    return float(np.degrees(np.arctan2(f[0], f[2])))
