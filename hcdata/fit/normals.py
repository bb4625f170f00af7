"""Outward normals for the fitter's scan samples, whatever the scan's triangle winding.

    normals = orient_normals(points, normals, keypoints3d)

The surface term needs to know which side of the scan is outside. Scans are usually wound
consistently (then their normals are kept, or all flipped when they point in), but some are not.
The triangulated skeleton says where the inside is: a point's outward direction points away from
the nearest bone segment. When at least ``agree`` of the samples already point away from the
skeleton the mesh normals are kept, when at most 1 − ``agree`` they are all flipped, otherwise each
sample is oriented by its nearest bone.
"""
from __future__ import annotations

import numpy as np

from .keypoints import COCO

BONES = (("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
         ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
         ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("left_shoulder", "right_shoulder"),
         ("left_hip", "right_hip"), ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"))


def _segments(kp: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = {n: k for k, n in enumerate(COCO)}
    a, b = [], []
    for u, v in BONES:
        if valid[idx[u]] and valid[idx[v]]:
            a.append(kp[idx[u]])
            b.append(kp[idx[v]])
    mids = [(kp[idx["left_shoulder"]] + kp[idx["right_shoulder"]]) / 2,
            (kp[idx["left_hip"]] + kp[idx["right_hip"]]) / 2]
    if all(valid[idx[n]] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")):
        a.append(mids[0])
        b.append(mids[1])  # the spine
        if valid[idx["nose"]]:
            a.append(mids[0])
            b.append(kp[idx["nose"]])  # neck and head
    return np.array(a).reshape(-1, 3), np.array(b).reshape(-1, 3)


def away_from_skeleton(points: np.ndarray, kp: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    """Unit vectors from each point's nearest bone point to the point (None: no bones)."""
    a, b = _segments(kp, valid)
    if not len(a):
        return None
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    q = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None] - q, axis=2)
    near = q[np.arange(len(points)), np.argmin(d, axis=1)]
    out = points - near
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def orient_normals(points: np.ndarray, normals: np.ndarray, kp: np.ndarray, valid: np.ndarray,
                   agree: float = 0.8) -> tuple[np.ndarray, str]:
    """(outward normals, how: 'kept' | 'flipped' | 'per point' | 'kept (no skeleton)')."""
    away = away_from_skeleton(points, kp, valid)
    if away is None:
        return normals, "kept (no skeleton)"
    dots = (normals * away).sum(1)
    frac = float((dots > 0).mean())
    if frac >= agree:
        return normals, "kept"
    if frac <= 1 - agree:
        return -normals, "flipped"
    return np.where(dots[:, None] < 0, -normals, normals), "per point"
