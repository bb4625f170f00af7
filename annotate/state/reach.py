"""How far a positive click reaches from its class's pre-label region, and what it may take
(issue 26).

A positive click for class C in a view whose pre-labels already give C a region R says "C
reaches to here". SAM answers one point on bare skin or a one-colour outfit with the whole
limb or the whole person (a click on the elbow strip that the prior called upper arm: every
MobileSAM candidate is the forearm with the hand, 3.8k px for a 180 px error), and that mask
laid over R takes the neighbours' correct pixels. So the object's mask is SAM's answer limited
to the click's reach: R itself, and around each positive point p at distance d from R the
pixels within ``BAND · d + r0`` of R and within ``DISC · (d + r0)`` of p (r0 = edits.R_MIN of
the long side). A click next to R grows R up to and a little past the point; a click far from
R (d large) reaches as far as SAM's mask goes, so a poor pre-label region bounds little,
unless the point lies in a narrow pre-label piece ("Far clicks" below).

**What it may take** (``SPILL``): the pixels a positive click adds to its object are those the
view's pre-labels give to its class, to a class under one of the object's positive points
(what the annotator pointed at and says is C), or to nobody (255), plus a disc of
``DISC · r0`` around each positive point; the object keeps what it already held. SAM's answer
to a Lower_Clothing click on a long top that the prior called Upper_Clothing is the whole
outfit with the arms (37k px for an 8.9k px error on devdata): the arms are a class nobody
pointed at, so they stay. Measured on devdata (docs/label_effort.md): plain NoC@85 34.8 ->
33.4. Applied at every positive click's step of any object, whether or not the pre-labels give
its class a region (a lifted mask, a box or a pre-label head is not cut), only where
pre-labels are on.

**Bare classes** (``BARE``): a click for a class the view's pre-labels do not show at all is
infinitely far from R (d = ∞), so its disc is DISC · (e + r0) alone: a Left_Lower_Arm click on
a 14 px wrist sliver that the prior called hand took the whole hand (1.6k px) and carried 2.3k px
more into the other views. A region too small to start an object (edits.MIN_REGION) is still
the R the click reaches from. Measured on devdata (docs/label_effort.md): plain NoC@85 31.2 ->
30.7, session 11.9 -> 12.7 (one real scan's 3 px class; the other scans the same or better).

**Headed chains** (``HEADED``): a click in a view that already holds a lifted mask of its
class joins that object, so its chain starts with the lifted mask (or, with
edits.SEED_WITH_PRELABEL, with the pre-label region). Such a click reaches from what the view
showed as C before it: the object's mask after the previous step, with R for object 0.
Without this it was not limited at all: SAM's answer to a Lower_Clothing click on the belt of
a one-piece dress was the whole dress and the shoulder pieces, 29.8k px changed against 12.0k
limited (devdata, sabrinacaber upper_000). Measured on devdata (docs/label_effort.md):
session NoC@85 15.0 -> 14.3, plain 33.2 -> 33.1.

**Far clicks** (``FAR``): a click far from R (d large) is often on a small piece the prior
gave another class (a bracer the ground truth calls Lower_Clothing, 124 px from the skirt),
and SAM answers with everything of its colour (the bracer with both wings, 48.6k px for a
3.4k px error). Its disc is then bounded by how deep the point lies in its pre-label piece
(e, the distance to the nearest pixel the pre-labels give another value): DISC · (min(d, e) +
r0). A click deep inside a large mislabelled piece still reaches far. Measured on devdata
(docs/label_effort.md): plain NoC@85 33.1 -> 32.3, session 14.3 -> 12.2.

The limited mask is one more candidate of the prediction, the chosen one where it differs
from SAM's; the "next mask" key still shows SAM's own candidates. It is applied at the steps
of positive clicks (a negative click's re-decode is not limited to the reach: that was
measured, docs/label_effort.md, and cost clicks; it is shown only within what the object
held, edits.within), to object 0 of its class (pre-labels on) whose chain starts with a click,
a lifted mask or the pre-label region; not one that starts with a box. Only
static evidence (the view's pre-label map, the object's own points and its mask along its own
chain), so a label map stays a pure function of the prompts.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from hcdata.classes import IGNORE

from annotate.engines import Prediction
from annotate.state import edits

BAND = 2.0  # the reach from R, in multiples of the point's distance to R
DISC = 4.0  # the reach from the point, in multiples of (its distance to R + r0)
LIMIT = True  # False: SAM's mask unlimited (the tool before, for benchmarks)
FAR = True  # False: a far click's disc is not bounded by its pre-label piece (before)
HEADED = True  # False: chains headed by a lifted mask or the pre-labels are not limited (before)
BARE = True  # False: a click for a class the view's pre-labels do not show is not limited (before)
SPILL = True  # False: a positive click may take any class's pixels (the tool before)
HEADS = ("pre", "lift", "box")  # chain elements that are not clicks
MASK_HEADS = ("pre", "lift")  # heads that show the object's class before any click (HEADED)


def zone(region: np.ndarray, points, r0: float, pre: np.ndarray | None = None) -> np.ndarray | None:
    """Pixels a mask of the class may hold given its pre-label ``region`` and the positive
    ``points`` ((x, y) continuous image coordinates); None when ``region`` is empty. With
    ``pre`` (the view's pre-label map) and ``FAR``, a point's disc is bounded by the width of
    the pre-label piece it lies in (module docstring, "Far clicks"); with ``BARE`` an empty
    ``region`` is infinitely far, so each point keeps that disc alone ("Bare classes")."""
    region = region.astype(bool)
    h, w = region.shape
    bare = not region.any()
    if bare and not (BARE and FAR and pre is not None and points):
        return None
    # distance of every pixel centre to the nearest pixel centre of the region (none: infinitely far)
    dist = None if bare else cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2,
                                                   cv2.DIST_MASK_PRECISE)
    out = region.copy()
    depth: dict[int, np.ndarray] = {}  # pre-label value -> depth map of its pieces
    for x, y in points:
        iy, ix = edits.pixel_of((h, w), x, y)
        d = e = math.inf if bare else float(dist[iy, ix])
        if FAR and pre is not None and d > 0:
            v = int(pre[iy, ix])
            if v not in depth:
                depth[v] = piece_depths(pre, v)
            e = min(d, float(depth[v][iy, ix]))
        near = edits.disc((h, w), x, y, DISC * (e + r0))
        out |= near if bare else near & (dist <= BAND * d + r0)
    return out


def piece_depths(pre: np.ndarray, value: int) -> np.ndarray:
    """Per pixel of ``value`` in the pre-label map, the distance to the nearest pixel of another
    value (the frame's edge counts as another value): how deep it lies in its piece."""
    same = np.pad(pre == value, 1).astype(np.uint8)
    return cv2.distanceTransform(same, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def applies(chain: tuple) -> bool:
    """Whether an object with this chain is limited: a chain that starts with a click, or (with
    ``HEADED``) with a lifted mask or the pre-label region; not one that starts with a box."""
    if not (LIMIT and edits.PROMISES and chain):
        return False
    return chain[0][0] not in HEADS or (HEADED and chain[0][0] in MASK_HEADS)


def reach_source(chain: tuple, region: np.ndarray | None, held: np.ndarray | None) -> np.ndarray | None:
    """What a step's positive click reaches from: the class's pre-label ``region`` for a chain
    that starts with a click; for a chain headed by a lifted mask or the pre-label region, that
    region together with what the object showed before the click (``held``), the C the user
    sees there (module docstring, "Headed chains")."""
    if not applies(chain) or chain[0][0] not in MASK_HEADS or held is None:
        return region
    return held if region is None else region | held


def limit_step(pred: Prediction, chain: tuple, i: int, region: np.ndarray | None,
               alpha: np.ndarray, family: str, pre: np.ndarray | None = None) -> Prediction:
    """The prediction of step ``i`` of ``chain`` limited to the reach of the chain's positive
    clicks so far from ``region`` (the class's pre-label region; None: not limited), at a
    positive click's step."""
    c = chain[i]
    if region is None or c[0] in HEADS or not c[2]:
        return pred
    pts = edits.positive_clicks(chain[: i + 1])
    z = zone(region, pts, edits.R_MIN * max(alpha.shape), pre)
    return pred if z is None else edits.cut_to(pred, z, alpha, family)


def first_click_pixel(chain: tuple, i: int, shape) -> tuple[int, int] | None:
    """The clicked pixel (row, col) when step ``i`` decodes the chain's first click alone (the
    candidate choice then knows where the click landed: engines/choice.py), else None."""
    if i != 0 or not chain or chain[0][0] in HEADS or not edits.PROMISES:
        return None
    return edits.pixel_of(shape, chain[0][0], chain[0][1])


def spill_zone(pre: np.ndarray, cls: int, points, held: np.ndarray | None, r: float) -> np.ndarray:
    """Pixels a positive click for ``cls`` may add (module docstring, "What it may take"):
    those ``pre`` (the view's pre-label map) gives to ``cls``, to the class under any of the
    positive ``points`` ((x, y)), or to nobody; within ``r`` of a point; or ``held`` already."""
    touched = {int(cls), IGNORE} | {int(pre[edits.pixel_of(pre.shape, x, y)]) for x, y in points}
    out = np.isin(pre, sorted(touched))
    for x, y in points:
        out |= edits.disc(pre.shape, x, y, r)
    if held is not None:
        out |= held
    return out


def spill_step(pred: Prediction, chain: tuple, i: int, cls: int, pre: np.ndarray | None,
               held: np.ndarray | None, alpha: np.ndarray, family: str) -> Prediction:
    """The prediction of step ``i`` cut to spill_zone at a positive click's step (``pre`` None:
    pre-labels off, not limited; ``held``: the object's mask after step ``i - 1``)."""
    if not SPILL or not edits.PROMISES or pre is None or chain[i][0] in HEADS or not chain[i][2]:
        return pred
    z = spill_zone(pre, cls, edits.positive_clicks(chain[: i + 1]), held, DISC * edits.R_MIN * max(alpha.shape))
    return edits.cut_to(pred, z, alpha, family)
