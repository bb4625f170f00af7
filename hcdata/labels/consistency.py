"""Cross-view consistency of a label set: do two views give one surface point the same class?

Each interior labelled pixel of view a is unprojected with its depth, projected into every other
view b of the set, and compared with b's label where b sees the same surface: the pixel it lands
in has depth within ``DEPTH_TOL`` of the point's camera z in b. Interior: the pixel's 3×3
neighbourhood has one class and lies on the surface, in a and in b, so one-pixel discretization
at class borders and silhouettes does not count as disagreement. The score is the share of
compared pixels whose classes match (docs/labels.md).
"""
from __future__ import annotations

import cv2
import numpy as np

from hcdata.classes import IGNORE
from hcdata.renders import RenderedScan

# Normalized units (the scan spans [-1, 1]): the tolerance of hcdata annotate's depth test, 1 %
# of the extent. Depth is stored at 1e-4; an occluding limb is 0.05-0.5 in front.
DEPTH_TOL = 0.02


def interior(labels: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """H×W bool: labelled, and the 3×3 neighbourhood has one class and is all surface."""
    k = np.ones((3, 3), np.uint8)
    same = cv2.dilate(labels, k, borderType=cv2.BORDER_REPLICATE) == cv2.erode(
        labels, k, borderType=cv2.BORDER_REPLICATE)
    surface = cv2.erode((depth > 0).astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return same & surface & (labels != IGNORE)


def _unproject(K, w2c, ix, iy, z) -> np.ndarray:
    """Pixel centres (ix + 0.5, iy + 0.5) at camera depth z -> world points (OpenCV w2c)."""
    pix = np.stack([ix + 0.5, iy + 0.5, np.ones(len(ix))], 1)
    cam = (pix @ np.linalg.inv(K).T) * z[:, None]
    return (cam - w2c[:3, 3]) @ w2c[:3, :3]  # R^T (x_cam - t), row-wise


def consistency_counts(scan: RenderedScan, maps: dict[str, np.ndarray], tol: float = DEPTH_TOL,
                       max_pixels: int | None = None, seed: int = 0) -> tuple[int, int]:
    """(matching, compared) pixel pairs over all ordered view pairs of ``maps``.
    ``max_pixels``: use at most that many interior pixels per source view (seeded sample)."""
    rng = np.random.default_rng(seed)
    views = sorted(maps)
    for v in views:
        if not np.allclose(scan.camera(v).K[2], (0, 0, 1)):
            raise ValueError(f"{scan.path}: view {v}: K's last row is not (0, 0, 1)")
    depth = {v: scan.surface_depth(v) for v in views}
    inner = {v: interior(maps[v], depth[v]) for v in views}
    same = compared = 0
    for a in views:
        cam_a = scan.camera(a)
        iy, ix = np.nonzero(inner[a])
        if max_pixels is not None and len(iy) > max_pixels:
            keep = np.sort(rng.choice(len(iy), max_pixels, replace=False))
            iy, ix = iy[keep], ix[keep]
        if len(iy) == 0:
            continue
        pts = _unproject(cam_a.K, cam_a.w2c, ix, iy, depth[a][iy, ix])
        lab_a = maps[a][iy, ix]
        for b in views:
            if b == a:
                continue
            cam_b = scan.camera(b)
            # one 3×4 product: K's last row is (0, 0, 1), so the third coordinate is camera z
            P = cam_b.K @ cam_b.w2c[:3]
            uvz = pts @ P[:, :3].T + P[:, 3]
            z = uvz[:, 2]
            h, w = depth[b].shape
            with np.errstate(invalid="ignore", divide="ignore"):
                jx = np.floor(uvz[:, 0] / z)
                jy = np.floor(uvz[:, 1] / z)
            ok = (z > 0) & (jx >= 0) & (jx < w) & (jy >= 0) & (jy < h)
            jx, jy = jx[ok].astype(np.int64), jy[ok].astype(np.int64)
            seen = inner[b][jy, jx] & (np.abs(depth[b][jy, jx] - z[ok]) <= tol)
            compared += int(seen.sum())
            same += int((maps[b][jy[seen], jx[seen]] == lab_a[ok][seen]).sum())
    return same, compared


def cross_view_consistency(scan: RenderedScan, maps: dict[str, np.ndarray], **kw) -> float:
    """Share of compared interior pixels with the same class in both views (NaN if none)."""
    same, compared = consistency_counts(scan, maps, **kw)
    return same / compared if compared else float("nan")
