"""Brush strokes as pixels: exactly the pixels whose centres lie within the radius of the
polyline (docs/annotate.md, layer 5)."""
from __future__ import annotations

import cv2
import numpy as np


CHUNK = 1 << 20  # elements per batch of the exact distance (a few 8 MB arrays)
MARGIN = 2.0  # px: more than cv2's drawing is off by (half a pixel of bias, rounded thickness)


def _cv2_stroke(pts: np.ndarray, r: float, shape) -> np.ndarray:
    """cv2's fixed-point thick polyline + round caps: fast, within about a pixel of exact."""
    m = np.zeros(shape, np.uint8)
    sh = 4  # sub-pixel shift bits
    P = np.round((pts - 0.5) * (1 << sh)).astype(np.int32)  # to the pixel-index frame
    rr = max(int(round(r * (1 << sh))), 0)
    if len(P) > 1:
        cv2.polylines(m, [P.reshape(-1, 1, 2)], False, 1, max(1, int(round(2 * r))), cv2.LINE_8, sh)
    for p in P:
        cv2.circle(m, tuple(int(v) for v in p), rr, 1, -1, cv2.LINE_8, sh)
    return m.astype(bool)


def _within(px: np.ndarray, pts: np.ndarray, r: float) -> np.ndarray:
    """For pixel centres px (N×2): within r of the polyline pts (exact point-segment distance)."""
    a = pts[:-1] if len(pts) > 1 else pts
    d = (pts[1:] - pts[:-1]) if len(pts) > 1 else np.zeros_like(pts)
    n2 = (d * d).sum(1)
    out = np.zeros(len(px), bool)
    step = max(1, CHUNK // len(a))  # pixels per batch: bounded memory for long strokes
    for i in range(0, len(px), step):
        c = px[i:i + step, None, :] - a[None]  # N×S×2
        t = np.clip((c * d[None]).sum(-1) / np.where(n2 > 0, n2, 1.0), 0.0, 1.0)
        e = c - t[..., None] * d[None]
        out[i:i + step] = ((e * e).sum(-1) <= r * r).any(1)
    return out


def _exact_windows(pts: np.ndarray, r: float, shape) -> np.ndarray:
    """stroke_mask by the exact distance in a window around each piece of the polyline, all
    pieces at once (segments cut into pieces no longer than max(2r, 8) px, so every window is
    small)."""
    h, w = shape
    a, b = (pts[:-1], pts[1:]) if len(pts) > 1 else (pts, pts)
    seg = b - a
    k = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / max(2 * r, 8.0)), 1).astype(np.int64)
    idx = np.repeat(np.arange(len(a)), k)
    j = np.arange(len(idx)) - np.repeat(np.cumsum(k) - k, k)  # piece number within its segment
    A = a[idx] + (j / k[idx])[:, None] * seg[idx]
    B = a[idx] + ((j + 1) / k[idx])[:, None] * seg[idx]
    x0 = np.floor(np.minimum(A[:, 0], B[:, 0]) - r).astype(np.int64)
    y0 = np.floor(np.minimum(A[:, 1], B[:, 1]) - r).astype(np.int64)
    ww = int(np.ceil((np.maximum(A[:, 0], B[:, 0]) + r - x0).max())) + 1
    hh = int(np.ceil((np.maximum(A[:, 1], B[:, 1]) + r - y0).max())) + 1
    m = np.zeros(shape, bool)
    step = max(1, CHUNK // (hh * ww))  # pieces per batch: bounded memory for 20,000-point strokes
    for i in range(0, len(A), step):
        a0, b0, xs, ys = A[i:i + step], B[i:i + step], x0[i:i + step], y0[i:i + step]
        gx = xs[:, None] + np.arange(ww)[None, :]  # P×W pixel columns
        gy = ys[:, None] + np.arange(hh)[None, :]  # P×H pixel rows
        cx = (gx + 0.5 - a0[:, :1])[:, None, :]  # P×1×W, relative to the piece's start
        cy = (gy + 0.5 - a0[:, 1:])[:, :, None]  # P×H×1
        d = b0 - a0
        n2 = (d * d).sum(1)
        dx, dy = d[:, 0, None, None], d[:, 1, None, None]
        t = np.clip((cx * dx + cy * dy) / np.where(n2 > 0, n2, 1.0)[:, None, None], 0.0, 1.0)
        hit = (cx - t * dx) ** 2 + (cy - t * dy) ** 2 <= r * r
        hit &= ((gx >= 0) & (gx < w))[:, None, :] & ((gy >= 0) & (gy < h))[:, :, None]
        p, iy, ix = np.nonzero(hit)
        m[gy[p, iy], gx[p, ix]] = True
    return m


def stroke_mask(stroke: dict, shape) -> np.ndarray:
    """Pixels whose centres (ix + 0.5, iy + 0.5) lie within ``radius`` of the stroke's polyline,
    exactly. cv2's thick lines and circles are off by up to a pixel (they paint down and right),
    so they only bound the answer: what cv2 paints MARGIN px thinner is inside, what it does
    not paint MARGIN px wider is outside, and the ring between is decided by the exact distance."""
    pts = np.asarray(stroke["points"], np.float64).reshape(-1, 2)
    r = float(stroke["radius"])
    if r <= 16:  # small brushes: a window around each segment costs less than the ring
        return _exact_windows(pts, r, shape)
    inner = _cv2_stroke(pts, r - MARGIN, shape) if r > MARGIN + 0.5 else np.zeros(shape, bool)
    ys, xs = np.nonzero(_cv2_stroke(pts, r + MARGIN, shape) & ~inner)
    keep = _within(np.stack([xs + 0.5, ys + 0.5], 1), pts, r)
    m = inner.copy()
    m[ys[keep], xs[keep]] = True
    return m
