"""The gain oracle: an annotator who clicks where the scan gains most (the session annotator).

All views are on screen (the UI's strip of thumbnails); each click is carried into the other
views (the tool's defaults). The next click (:func:`next_scan_click`): over every view, every
ground-truth class g and every 8-connected region of pixels that are g in the ground truth but
not in the label map, the region's gain in scan mIoU if it were fixed is computed exactly from
the pooled confusion matrix (g gains the region's pixels; each class the map shows there loses
them as false positives). The largest gain wins (ties: view order, then class id, then the
region's first pixel); the click lands on the region's interior-most pixel (exact Euclidean
distance transform, the RITM rule). It is a positive click for g, unless a mask of the class
shown there lies above g's mask in that view's overlap order (a positive g would be hidden
under it): then a negative click for that class. A click the annotator already made (same view,
class, sign, within a pixel) is not repeated: the next best region is taken, as a person moves
on when a click did not help. A click that lowered the scan mIoU is undone (Ctrl+Z; the click
still counts), and after ``GIVE_UP`` undone clicks on a class the annotator stops clicking it
(what is left there is brush work); with ``brush`` such a class is painted with lifted strokes
until strokes on it are undone ``GIVE_UP`` times too. ``undo=False`` keeps every click.
"""
from __future__ import annotations

import cv2
import numpy as np

from hcdata.classes import NUM_CLASSES

from annotate.simulate.regions import depth_inside, interior_point
from annotate.simulate.scan import ScanClick, ScanStroke, Truth, confusion

GIVE_UP = 2  # undone clicks on a class before the annotator stops clicking it (brush work)


def stroke_over(region: np.ndarray) -> tuple[float, list[list[float]]]:
    """A brush stroke a person would draw over a region: radius the region's half width (its
    largest distance to the boundary, minus half a pixel, at least half a pixel), along the
    main axis of its ridge (the pixels that deep), through the most interior pixel of each
    radius-long stretch (ties: the one nearest the stretch's middle). A region's thinner
    branches are left for later strokes."""
    dist = depth_inside(region)
    r = max(0.5, float(dist.max()) - 0.5)
    ys, xs = np.nonzero(dist >= dist.max() - 0.5)  # the ridge: the stroke stays inside
    pts = np.stack([xs, ys], 1).astype(np.float64)
    if len(pts) == 1:
        return r, [[xs[0] + 0.5, ys[0] + 0.5]]
    centred = pts - pts.mean(0)
    _w, vecs = np.linalg.eigh(centred.T @ centred)
    t = centred @ vecs[:, -1]
    bins = np.floor((t - t.min()) / max(r, 1.0)).astype(np.int64)
    out = []
    for b in np.unique(bins):
        i = np.flatnonzero(bins == b)
        off = np.hypot(*(pts[i] - pts[i].mean(0)).T)  # ties (at the ends): nearest the middle
        j = i[np.argmax(dist[ys[i], xs[i]] - 1e-3 * off)]
        out.append([xs[j] + 0.5, ys[j] + 0.5])
    return r, out


def _error_mask(truth: Truth, maps: dict[str, np.ndarray], view: str, g: int) -> np.ndarray:
    return truth.valid[view] & (truth.gt[view] == g) & (maps[view] != g)


def _regions(conf: np.ndarray, err_of, classes) -> list[tuple[float, int, int, tuple[int, int]]]:
    """(gain in scan mIoU, class g, region index, first pixel) per error region of one view:
    ``err_of(g)`` is the view's mask of pixels that are g but not shown as g."""
    present = conf.sum(1) > 0
    inter = np.diag(conf[:, :NUM_CLASSES]).astype(np.float64)
    union = (conf.sum(1) + conf[:, :NUM_CLASSES].sum(0) - inter).astype(np.float64)
    safe = np.where(union > 0, union, 1.0)
    out = []
    for g in classes:
        err, lab = err_of(g)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(err.astype(np.uint8), connectivity=8)
        if n <= 1:
            continue
        inside = comp > 0
        shown = np.bincount(comp[inside].astype(np.int64) * 256 + lab[inside],
                            minlength=n * 256).reshape(n, 256)[1:, :NUM_CLASSES].astype(np.float64)
        area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        gain = area / safe[g]
        # each class c shown there loses its pixels there as false positives
        lose = np.where(present & (union > 0), inter / np.maximum(safe - shown, 1.0) - inter / safe, 0.0)
        gain += lose.sum(1)
        gain /= present.sum()
        for k in range(n - 1):
            out.append((float(gain[k]), int(g), k + 1,
                        (int(stats[k + 1, cv2.CC_STAT_TOP]), int(stats[k + 1, cv2.CC_STAT_LEFT]))))
    return out


def next_scan_click(ann, truth: Truth, maps: dict[str, np.ndarray], made=(), skip=(),
                    brush=(), painted=()) -> ScanClick | ScanStroke | None:
    """The annotator's next action on the scan (module docstring); None when nothing is left.
    ``made``: (view, cls, positive, x, y) of the clicks made so far, which are not repeated;
    ``skip``: classes not clicked any more; of those, ``brush`` are painted instead (a stroke
    over the region, unless ``painted`` holds its (view, cls, first pixel))."""
    conf = confusion(truth, maps)
    cands = []
    for vi, v in enumerate(ann.views):
        wrong = truth.valid[v] & (truth.gt[v] != maps[v])
        classes = [int(g) for g in np.unique(truth.gt[v][wrong]) if int(g) not in skip or int(g) in brush]
        for gain, g, k, first in _regions(conf, lambda g, v=v: (_error_mask(truth, maps, v, g), maps[v]),
                                          classes):
            cands.append((-gain, vi, g, first, k))
    cands.sort(key=lambda t: t[:4])
    for neg_gain, vi, g, first, k in cands:
        v = ann.views[vi]
        if g in skip and g in brush and (v, g, first) in painted:
            continue
        _n, comp, _s, _c = cv2.connectedComponentsWithStats(
            _error_mask(truth, maps, v, g).astype(np.uint8), connectivity=8)
        if g in skip:  # given up on clicks: the brush
            r, pts = stroke_over(comp == k)
            return ScanStroke(v, g, r, pts, -neg_gain, first=first)
        x, y = interior_point(comp == k)
        cls, positive = g, True
        over = _covering_mask_above(ann, v, g, int(x), int(y))
        if over is not None:
            cls, positive = over, False
        if cls in skip:
            continue  # it would be a negative click on a class given up: the region is left
        if any(m[0] == v and m[1] == cls and m[2] == positive and abs(m[3] - x) <= 1
               and abs(m[4] - y) <= 1 for m in made):
            continue
        return ScanClick(v, x, y, positive, int(cls), -neg_gain)
    return None


def _covering_mask_above(ann, view: str, g: int, ix: int, iy: int) -> int | None:
    """The class of a later object's mask covering (ix, iy), above class g's object in the
    order of first points, or None. The oracle then says "not that class" there: the mask on top
    is what shows the error (a positive click for g would show through near its point too,
    compose's overlap rule; the negative click was measured the cheaper strategy,
    docs/label_effort.md)."""
    order = [k for k, _pts in ann.objects(view)]
    gkey = ann.object_key(g)
    if gkey not in order:
        return None  # g's first point now: its object goes on top
    top = None
    for key, cls, crop, _i, _n in ann.mask_crops(view):
        if order.index(key) > order.index(gkey):
            h, w = crop.m.shape
            if crop.y0 <= iy < crop.y0 + h and crop.x0 <= ix < crop.x0 + w and crop.m[iy - crop.y0, ix - crop.x0]:
                top = cls
    return top


class OracleAnnotator:
    """The gain oracle as a strategy of simulate_session (module docstring)."""

    def __init__(self, undo: bool = True, brush: bool = False):
        self.undo, self.brush = undo, brush
        self.made: list[tuple] = []
        self.painted: set[tuple] = set()
        self.undone: dict[int, int] = {}  # class -> clicks on it that were undone
        self.undone_strokes: dict[int, int] = {}

    def next(self, ann, truth: Truth, maps: dict):
        skip = {c for c, n in self.undone.items() if n >= GIVE_UP}
        paint = {c for c in skip if self.undone_strokes.get(c, 0) < GIVE_UP} if self.brush else set()
        return next_scan_click(ann, truth, maps, self.made, skip, paint, self.painted)

    def told(self, c, undone: bool) -> None:
        if isinstance(c, ScanStroke):
            self.painted.add((c.view, c.cls, c.first))
        else:
            self.made.append((c.view, c.cls, c.positive, c.x, c.y))
        if undone:
            counts = self.undone_strokes if isinstance(c, ScanStroke) else self.undone
            counts[c.cls] = counts.get(c.cls, 0) + 1
