"""Where the masks of two objects overlap in a view, which one the label map shows (issue 26).

Objects are painted in the order of their first point (compose.py, layer 4). With ``NEAREST``,
a pixel that an earlier object already shows goes to the later one only where the later one's
nearest own positive click is at least as near as the earlier one's: each click says "this is
C here", and the nearer click is the more local word. Objects without an own positive click in
the view (a lifted mask, a box) are infinitely far, so between two of them, and for a later
clicked object over one of them, the later object still wins as before; a later lifted mask no
longer covers what the annotator clicked in the view. Off with ``edits.PROMISES`` (the tool
before issue 26, for benchmarks).

Why: a positive click grows its object's SAM mask, and a newer object's growth used to cover
what an older object held however the annotator had clicked it. On devdata (magdaig, fishnet
sleeves the pre-labels call Upper_Clothing) a positive Upper_Clothing click on a 1.3k px strip
grew the top over the forearm the annotator had clicked Left_Lower_Arm twice in that view (that
class's IoU −0.27; docs/label_effort.md).
"""
from __future__ import annotations

import numpy as np

from annotate.state import edits

NEAREST = True  # False: a later object wins wherever masks overlap (the tool before)


def paint_objects(lab: np.ndarray, objects: list[tuple[int, object, np.ndarray]]) -> None:
    """Paint ``objects`` into ``lab`` (in place), in order: (class, Crop of its mask, its
    positive clicks in the view as an N×2 array of (x, y) image coordinates, maybe empty:
    edits.positive_clicks of its chain)."""
    if not (NEAREST and edits.PROMISES):
        for cls, crop, _pts in objects:
            crop.window(lab)[crop.m] = cls
        return
    owner = np.full(lab.shape, -1, np.int32)
    for j, (cls, crop, pts) in enumerate(objects):
        m = crop.m
        if not m.size:
            continue
        own = crop.window(owner)
        taken = m & (own >= 0)
        if taken.any():
            m = m.copy()
            ys, xs = np.nonzero(taken)
            gy, gx = ys + crop.y0, xs + crop.x0
            d_new = _nearest_sq(gx, gy, pts)
            d_old = np.full(len(ys), np.inf)
            held_by = own[ys, xs]
            for k in np.unique(held_by):
                sel = held_by == k
                d_old[sel] = _nearest_sq(gx[sel], gy[sel], objects[k][2])
            lose = d_new > d_old
            m[ys[lose], xs[lose]] = False
        crop.window(lab)[m] = cls
        own[m] = j


def _nearest_sq(gx: np.ndarray, gy: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Squared distance of each pixel centre (gx + 0.5, gy + 0.5) to the nearest of ``pts``
    (infinite without points)."""
    if not len(pts):
        return np.full(len(gx), np.inf)
    dx = gx[:, None] + 0.5 - pts[None, :, 0]
    dy = gy[:, None] + 0.5 - pts[None, :, 1]
    return (dx * dx + dy * dy).min(1)
