"""The click rule of the simulated annotators: where a person clicks on an error region.

Exact Euclidean distance transform of the region padded by one background pixel (so the image
border counts as a boundary, as in RITM's ``get_next_points``); the click lands on its maximum,
ties to the first pixel in row-major order.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Click:
    x: float  # continuous image coordinates: pixel (ix, iy) has its centre at (ix + .5, iy + .5)
    y: float
    positive: bool


def iou(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """IoU of two boolean masks over the valid pixels (1.0 when both are empty)."""
    if valid is not None:
        pred, gt = pred & valid, gt & valid
    union = int((pred | gt).sum())
    return 1.0 if union == 0 else float((pred & gt).sum()) / union


def next_click(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> Click | None:
    """The protocol's next click for a binary prediction against a binary ground truth."""
    pred, gt = pred.astype(bool), gt.astype(bool)
    if valid is not None:
        pred, gt = pred & valid, gt & valid
    best = None  # (area, -sign order, region, positive)
    for positive, err in ((True, gt & ~pred), (False, pred & ~gt)):
        if not err.any():
            continue
        _n, comp, stats, _ = cv2.connectedComponentsWithStats(err.astype(np.uint8), connectivity=8)
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        area = int(stats[k, cv2.CC_STAT_AREA])
        if best is None or area > best[0]:  # equal areas: the false negative (checked first)
            best = (area, comp == k, positive)
    if best is None:
        return None
    _, region, positive = best
    x, y = interior_point(region)
    return Click(x, y, positive)


def depth_inside(region: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance of each region pixel to the nearest pixel outside it, the image
    border counting as outside (the region padded by one background pixel, as RITM does)."""
    padded = np.pad(region.astype(np.uint8), 1)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def interior_point(region: np.ndarray) -> tuple[float, float]:
    """The region's interior-most pixel centre (ties: the first in row-major order)."""
    dist = depth_inside(region)
    iy, ix = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return ix + 0.5, iy + 0.5


def interior_points(mask: np.ndarray, n: int = 3, min_area: int = 4) -> list[Click]:
    """Positive points on a known mask: the interior-most point of each of its ``n`` largest
    connected parts (same rule as the clicks, so a propagated prompt sits where a person would
    click)."""
    mask = mask.astype(bool)
    if not mask.any():
        return []
    _count, comp, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable")[:n] + 1
    out = []
    for k in order:
        if stats[k, cv2.CC_STAT_AREA] < min_area and out:
            break
        x, y = interior_point(comp == k)
        out.append(Click(x, y, True))
    return out
