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
R (d large) reaches as far as SAM's mask goes, so a poor pre-label region bounds little.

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

The limited mask is one more candidate of the prediction, the chosen one where it differs
from SAM's; the "next mask" key still shows SAM's own candidates. It is applied at the steps
of positive clicks (a negative click's re-decode is not limited to the reach: that was measured,
docs/label_effort.md, and cost clicks; it is shown only within what the object held,
edits.within), to object 0 of a class whose chain starts with a click
(not a lifted mask, a box or a seeded pre-label head). Only static evidence (the view's
pre-label map and the object's own points), so a label map stays a pure function of the
prompts.
"""
from __future__ import annotations

import cv2
import numpy as np

from hcdata.classes import IGNORE

from annotate.engines import Prediction
from annotate.state import edits

BAND = 2.0  # the reach from R, in multiples of the point's distance to R
DISC = 4.0  # the reach from the point, in multiples of (its distance to R + r0)
LIMIT = True  # False: SAM's mask unlimited (the tool before, for benchmarks)
SPILL = True  # False: a positive click may take any class's pixels (the tool before)
HEADS = ("pre", "lift", "box")  # chain elements that are not clicks


def zone(region: np.ndarray, points, r0: float) -> np.ndarray | None:
    """Pixels a mask of the class may hold given its pre-label ``region`` and the positive
    ``points`` ((x, y) continuous image coordinates); None when ``region`` is empty."""
    region = region.astype(bool)
    if not region.any():
        return None
    h, w = region.shape
    # distance of every pixel centre to the nearest pixel centre of the region
    dist = cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    out = region.copy()
    yy, xx = np.ogrid[:h, :w]
    for x, y in points:
        iy, ix = edits.pixel_of((h, w), x, y)
        d = float(dist[iy, ix])
        near = (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= (DISC * (d + r0)) ** 2
        out |= near & (dist <= BAND * d + r0)
    return out


def applies(chain: tuple) -> bool:
    """Whether an object with this chain is limited (a chain that starts with a click)."""
    return LIMIT and edits.PROMISES and bool(chain) and chain[0][0] not in HEADS


def limit_step(pred: Prediction, chain: tuple, i: int, region: np.ndarray | None,
               alpha: np.ndarray, family: str) -> Prediction:
    """The prediction of step ``i`` of ``chain`` limited to the reach of the chain's positive
    clicks so far from ``region`` (the class's pre-label region; None: not limited), at a
    positive click's step."""
    c = chain[i]
    if region is None or c[0] in HEADS or not c[2]:
        return pred
    pts = _positive_points(chain, i)
    z = zone(region, pts, edits.R_MIN * max(alpha.shape))
    return pred if z is None else edits.cut_to(pred, z, alpha, family)


def first_click_pixel(chain: tuple, i: int, shape) -> tuple[int, int] | None:
    """The clicked pixel (row, col) when step ``i`` decodes the chain's first click alone (the
    candidate choice then knows where the click landed: engines/choice.py), else None."""
    if i != 0 or not chain or chain[0][0] in HEADS or not edits.PROMISES:
        return None
    return edits.pixel_of(shape, chain[0][0], chain[0][1])


def _positive_points(chain: tuple, i: int) -> list[tuple[float, float]]:
    """(x, y) of the positive clicks among the chain's first ``i + 1`` elements."""
    return [(c[0], c[1]) for c in chain[: i + 1] if c[0] not in HEADS and c[2]]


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
    z = spill_zone(pre, cls, _positive_points(chain, i), held, DISC * edits.R_MIN * max(alpha.shape))
    return edits.cut_to(pred, z, alpha, family)
