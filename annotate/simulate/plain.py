"""The plain annotator: clicks where the scan looks most wrong, knowing nothing of the tool.

Each click goes to the interior-most pixel (exact Euclidean distance transform, the RITM rule)
of the largest 4-connected wrong region over all views: for each view and each ground-truth
class g, the 4-connected components of the scored pixels that are g but shown otherwise; the
largest wins (ties: view order, class id, the region's first pixel in row-major order). The
click is positive for g, or negative for the class shown there when that class was already
clicked in that view (a point of the annotator's own, not a lifted entry): what a person does
who sees the wrong class where they already said what it is. No undo, no brush; a click that
did nothing is made again where the same region still is largest (as the issue's trace: 19
negative clicks on one collar).
"""
from __future__ import annotations

import cv2
import numpy as np

from hcdata.classes import IGNORE

from annotate.simulate.regions import interior_point
from annotate.simulate.scan import ScanClick, Truth


def largest_wrong_region(truth: Truth, maps: dict, views: list[str]):
    """(view, true class, region mask) of the largest 4-connected wrong region, or None."""
    best = None  # (area, -view index, -class, -first pixel) ordering via explicit comparisons
    for vi, v in enumerate(views):
        gt, lab = truth.gt[v], maps[v]
        wrong = truth.valid[v] & (gt != lab)
        if not wrong.any():
            continue
        for g in np.unique(gt[wrong]):
            err = wrong & (gt == g)
            n, comp, stats, _ = cv2.connectedComponentsWithStats(err.astype(np.uint8), connectivity=4)
            if n <= 1:
                continue
            k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))  # ties: the first label, row-major
            area = int(stats[k, cv2.CC_STAT_AREA])
            if best is None or area > best[0]:
                best = (area, v, int(g), comp, k)
    if best is None:
        return None
    _a, v, g, comp, k = best
    return v, g, comp == k


class PlainAnnotator:
    """The plain protocol as a strategy of simulate_session (module docstring)."""

    undo = False

    def next(self, ann, truth: Truth, maps: dict) -> ScanClick | None:
        hit = largest_wrong_region(truth, maps, ann.views)
        if hit is None:
            return None
        v, g, region = hit
        x, y = interior_point(region)
        shown = int(maps[v][int(y), int(x)])
        clicked = {int(p["class"]) for p in ann.state["views"][v]["points"] if "lift" not in p}
        if shown != IGNORE and shown in clicked:
            return ScanClick(v, x, y, False, shown, float(region.sum()))
        return ScanClick(v, x, y, True, g, float(region.sum()))

    def told(self, c, undone: bool) -> None:
        pass
