"""How well a mask agrees with a view's image: its boundary on image edges, its inside unlike
its outside (issue 26: a lifted mask never silently overwrites better evidence).

Scores only the mask's boundary inside the person (the silhouette's own outline is given), so
two masks are compared on where they differ from the silhouette:

* edge: the mean gradient magnitude (Sobel, CIELAB lightness) on the mask's inner boundary, over
  the mean gradient inside the person;
* colour: the distance of the mean CIELAB colour of a band just inside the boundary from that of
  a band just outside (within the person), over their pooled standard deviation.

``score = edge + colour``; a mask with no boundary inside the person scores ``NEUTRAL``.
"""
from __future__ import annotations

import cv2
import numpy as np

BAND = 3  # px: width of the bands either side of the boundary
NEUTRAL = 1.0


def image_terms(rgb: np.ndarray, alpha: np.ndarray) -> dict:
    """What every score of a view reuses: CIELAB, gradient magnitude, its mean in the person."""
    lab = cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2LAB).astype(np.float32)
    L = lab[..., 0]
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    grad = np.hypot(gx, gy)
    a = alpha.astype(bool)
    inner = cv2.erode(a.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return {"lab": lab, "grad": grad, "inside": inner, "alpha": a,
            "mean_grad": float(grad[inner].mean()) if inner.any() else 1.0}


def score(terms: dict, mask: np.ndarray) -> float:
    """Agreement of ``mask`` with the image (module docstring); higher is better."""
    m = mask.astype(bool) & terms["alpha"]
    k = np.ones((3, 3), np.uint8)
    mu = m.astype(np.uint8)
    boundary = m & ~cv2.erode(mu, k).astype(bool) & terms["inside"]
    if not boundary.any():
        return NEUTRAL
    edge = float(terms["grad"][boundary].mean()) / max(terms["mean_grad"], 1e-6)
    kb = np.ones((2 * BAND + 1, 2 * BAND + 1), np.uint8)
    band_in = m & ~cv2.erode(mu, kb).astype(bool)
    band_out = cv2.dilate(mu, kb).astype(bool) & ~m & terms["alpha"]
    if not band_in.any() or not band_out.any():
        return edge
    a, b = terms["lab"][band_in], terms["lab"][band_out]
    spread = float(np.sqrt((a.var(0).sum() + b.var(0).sum()) / 2)) + 1.0
    colour = float(np.linalg.norm(a.mean(0) - b.mean(0))) / spread
    return edge + colour
