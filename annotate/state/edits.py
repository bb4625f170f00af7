"""Pre-labels as editable starting masks, and what a click guarantees (issue 26).

What the annotator sees as class C in a view is one editable object: the pre-label region of C
(layer 2 of compose.py) and the mask of object (C, 0) together. A positive click adds SAM's
answer to it; a negative click takes C away around the point from both, so the pixels the
pre-labels gave C can be removed with the one tool that means "not this". Removed pixels fall
back to the layer beneath (the propagated prior where it labels them), else to unlabelled (255).

Seeding (``SEED_WITH_PRELABEL``, off by default): the object's first click prompts SAM with the
pre-label region (a ``("pre", C)`` element heading the chain: the region's interior-most point,
its box while the positive clicks lie inside it, and the region as ``mask_input``), and the
object's mask then *replaces* the region. Measured on the RenderPeople scan of devdata
(docs/label_effort.md): a first positive click there gained fewer correct pixels seeded than
unseeded (mean 8.9k against 10.8k over 31 class-views; Hair in face_000 IoU 0.21 against 0.75):
SAM keeps to a poor pre-label region it is given. So the default adds SAM's unseeded answer.

A click is a promise about its pixel, kept whatever SAM answers:

* a **negative** click for C removes C around the point: the removal region is SAM's segment of
  the thing under the point (its single-point candidates, the largest that holds the point, holds
  none of the object's positive points and covers at most ``MAX_REMOVE_SHARE`` of the person),
  plus a disc of radius ``R_MIN`` of the image's long side (one more decoder call, made only
  where something still shows C at the point); it is taken out of the object's mask,
  and, in the composed map, out of whatever else shows C there: the pre-label region, the
  propagated prior, another object of C, an older stroke. With ``SPLIT``, a candidate that
  holds one of the object's positive points is not passed over but **split between the
  points**: cut to the pixels nearer the negative point than every positive point. The
  annotator said where C is and where it is not, so the boundary lies between. On a fishnet
  sleeve (devdata, magdaig), every candidate without the forearm's positive point was a mesh
  cell, and a negative Left_Lower_Arm click at the elbow took 57 px of a 1.7k px error; split,
  1.6k px (plain NoC@85 32.3 -> 31.2, docs/label_effort.md). With ``SPLIT_NEAR`` the split
  part also lies within the distance from the negative point to the nearest positive point:
  the negative point's Voronoi cell alone reaches to the far side of the garment (a negative
  Lower_Clothing click on a 1.3k px strip took 8.7k px of the trousers; devdata, the
  RenderPeople scan), the nearer positive point says how far C's boundary can be (session
  NoC@85 12.7 -> 10.0, docs/label_effort.md);
* a **negative** click never adds to its object: SAM's re-decode with the negative point is
  shown only inside the mask the object held before it (``NEG_WITHIN``; the chain still
  continues from SAM's own logits). On a bare arm, SAM's answer to "not here" was at times the
  whole arm: a negative Left_Upper_Arm click on a 99 px strip grew the object over 2.4k px of
  forearm (devdata);
* a **positive** click for C gives its pixel class C: when SAM's mask misses the point, a disc
  of radius ``R_MIN`` around it joins the mask; when an object above C covers it, C's mask shows
  through in the connected part of the overlap that holds the point.

Promises are kept in the order the clicks were made (ids count up across points and strokes),
so the newer word wins: a later stroke over a click's pixel, a later click claiming it, or a
later negative click of the same object whose answer no longer holds an earlier positive point.
"""
from __future__ import annotations

import cv2
import numpy as np

from hcdata.classes import IGNORE

from annotate.engines import Prediction
from annotate.views import surface

SEED_WITH_PRELABEL = False  # see the module docstring (measured)
PROMISES = True  # False: the tool before issue 26 (benchmarks): a click edits only SAM's mask,
# a carried box bounds every decode, a lifted mask is not weighed against the pre-labels, a
# later object wins an overlap (overlap.py)
R_MIN = 0.005  # of the image's long side (2.6 px at 512²): the least a click changes around it
MAX_REMOVE_SHARE = 0.5  # a removal candidate covering more of the person is the person
SPLIT = True  # a removal candidate holding a positive point is split between the points
SPLIT_NEAR = True  # ... and bounded by the nearest positive point's distance (False: before)
NEG_WITHIN = True  # a negative click's re-decode is shown inside the object's mask before it
MIN_REGION = surface.MIN_PIXELS  # a pre-label region smaller than this starts no object


def id_number(pid) -> int:
    """The counter behind an id ("p12", "s13"): the order edits were made in (-1 if none)."""
    s = str(pid or "")
    digits = s[len(s.rstrip("0123456789")):]
    return int(digits) if digits else -1


def sq_dist(shape, x: float, y: float) -> np.ndarray:
    """Squared distance of every pixel centre of an image of ``shape`` to the point (x, y)."""
    h, w = shape
    yy, xx = np.ogrid[:h, :w]
    return (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2


def disc(shape, x: float, y: float, r: float | None = None) -> np.ndarray:
    """Pixels whose centres lie within r of (x, y) (default R_MIN of the long side, at least
    the pixel itself)."""
    r = max(0.5, R_MIN * max(shape)) if r is None else r
    return sq_dist(shape, x, y) <= r * r


def positive_clicks(chain: tuple) -> list[tuple[float, float]]:
    """(x, y) of a chain's positive clicks (its own and carried points; not a lifted mask, a
    pre-label head or a box)."""
    return [(c[0], c[1]) for c in chain if c[0] not in ("pre", "lift", "box") and c[2]]


def pixel_of(shape, x: float, y: float) -> tuple[int, int]:
    h, w = shape
    return min(max(int(np.floor(y)), 0), h - 1), min(max(int(np.floor(x)), 0), w - 1)


def pre_prompt(region: np.ndarray, alpha: np.ndarray, family: str) -> surface.MaskPrompt | None:
    """The pre-label region of a class as the head of its object's chain (None: too small)."""
    if int(region.sum()) < MIN_REGION:
        return None
    lp = surface.prompt_from_projection(region, alpha, family)
    return None if lp.empty else lp


def box_for_clicks(box, chain) -> np.ndarray | None:
    """A carried box (a lifted mask's, a pre-label region's) as long as every positive click of
    the chain lies inside it; None once one lies outside: the click says the class reaches
    beyond the box, which would otherwise bound every later decode of the object."""
    b = np.asarray(box, np.float64)
    if not PROMISES:
        return b
    for c in chain:
        if c[0] in ("pre", "lift", "box") or not c[2]:
            continue
        if not (b[0] <= c[0] <= b[2] and b[1] <= c[1] <= b[3]):
            return None
    return b


def removal_region(candidates, x: float, y: float, keep, alpha: np.ndarray) -> np.ndarray:
    """What a negative click at (x, y) takes away: of ``candidates`` (the engine's masks for a
    single positive point there), the largest that holds the point, none of ``keep`` (the
    object's positive points, (x, y) pairs) and at most MAX_REMOVE_SHARE of the person; plus a
    disc of R_MIN. With SPLIT, a candidate holding a positive point is cut to the pixels nearer
    (x, y) than every one of ``keep`` (with SPLIT_NEAR, and within the nearest one's distance of
    (x, y)) instead of passed over."""
    shape = alpha.shape
    iy, ix = pixel_of(shape, x, y)
    keep_px = [pixel_of(shape, kx, ky) for kx, ky in keep]
    cap = MAX_REMOVE_SHARE * max(int(alpha.sum()), 1)
    nearer = _nearer_than_all(shape, (x, y), keep) if SPLIT and keep_px else None
    if nearer is not None and SPLIT_NEAR:  # no farther than the nearest positive point
        nearer &= disc(shape, x, y, min(float(np.hypot(kx - x, ky - y)) for kx, ky in keep))
    best, best_n = None, 0
    for cand in candidates:
        m = cand & alpha
        if nearer is not None and any(m[a, b] for a, b in keep_px):
            m = m & nearer  # split between the points (module docstring)
        n = int(m.sum())
        if not m[iy, ix] or n > cap or n <= best_n or any(m[a, b] for a, b in keep_px):
            continue
        best, best_n = m, n
    out = disc(shape, x, y)
    if best is not None:
        out |= best
    for a, b in keep_px:  # a disc never takes a positive point's pixel either
        out[a, b] = False
    return out & alpha


def _nearer_than_all(shape, p, others) -> np.ndarray:
    """Pixels whose centres lie strictly nearer ``p`` than every point of ``others`` ((x, y))."""
    dp = sq_dist(shape, *p)
    out = np.ones(shape, bool)
    for ox, oy in others:
        out &= dp < sq_dist(shape, ox, oy)
    return out


def within(pred: Prediction, chain: tuple, i: int, held: np.ndarray | None) -> Prediction:
    """At a negative click's step ``i``: every candidate of ``pred`` cut to ``held`` (the
    object's mask after step ``i - 1``), SAM's logits and pick unchanged, so the next click
    continues from SAM's own answer. ``pred`` itself at other steps or without ``held``."""
    c = chain[i]
    if not (NEG_WITHIN and PROMISES) or held is None or c[0] in ("pre", "lift", "box") or c[2]:
        return pred
    return Prediction(None, pred.scores, pred.low_res, pred.best,
                      make=lambda k: pred.mask(k) & held, n=pred.n)


def edit_mask(mask: np.ndarray, chain: tuple, removal, alpha: np.ndarray) -> np.ndarray:
    """An object's mask with its clicks' promises kept, in chain order: a negative click's
    removal region out where SAM's answer still holds its pixel, a positive click's pixel in (a disc
    of R_MIN when SAM missed it)."""
    m = mask & alpha
    seeded = bool(chain) and chain[0][0] == "pre"
    last_neg = max((i for i, c in enumerate(chain) if c[0] not in ("pre", "lift", "box") and not c[2]),
                   default=-1)
    for i, c in enumerate(chain):
        if c[0] in ("pre", "lift", "box"):
            continue
        x, y, positive = c
        iy, ix = pixel_of(m.shape, x, y)
        if positive:  # a later negative click of the object may take the pixel (the newer word)
            if i > last_neg and not m[iy, ix]:
                m = m | (disc(m.shape, x, y) & alpha)
        elif m[iy, ix] or seeded:  # SAM kept the negative pixel (or holds the pre-label region):
            m = m & ~removal(x, y)  # take its segment out; where SAM honoured it, its answer stands
    return m


def edited(pred: Prediction, chain: tuple, removal, alpha: np.ndarray) -> Prediction:
    """``pred`` with every candidate passed through edit_mask (the chain's logits unchanged: the
    next click continues from SAM's own answer; the promises are re-applied on top)."""
    if not PROMISES or not any(c[0] not in ("pre", "lift", "box") for c in chain):
        return pred
    return Prediction(None, pred.scores, pred.low_res, pred.best,
                      make=lambda i: edit_mask(pred.mask(i), chain, removal, alpha), n=pred.n)


def keep_promises(lab: np.ndarray, under: np.ndarray, points: list[dict], strokes: list[dict],
                  object_mask, removal, stroke_covers) -> None:
    """The composed map (in place) with every own click's promise kept, oldest first, unless a
    later stroke covers its pixel. ``under``: layers 1-3 (what a removed pixel falls back to
    where it is another class); ``object_mask(point)``: the mask of the point's object (or None);
    ``removal(point)``: a negative click's removal region; ``stroke_covers(stroke, iy, ix)``."""
    if not PROMISES:
        return
    later_strokes = sorted(((id_number(s.get("id")), s) for s in strokes), key=lambda t: t[0])
    for p in points:
        if "lift" in p or "box" in p:
            continue
        cls = int(p["class"])
        iy, ix = pixel_of(lab.shape, p["x"], p["y"])
        if bool(p["positive"]) == (lab[iy, ix] == cls):
            continue
        n = id_number(p.get("id"))
        if any(k > n and stroke_covers(s, iy, ix) for k, s in later_strokes):
            continue
        if p["positive"]:
            m = object_mask(p)
            if m is None or not m[iy, ix]:
                continue  # a later negative click of its own object took the pixel
            hidden = m & (lab != cls)
            _n, comp = cv2.connectedComponents(hidden.astype(np.uint8), connectivity=4)
            lab[comp == comp[iy, ix]] = cls
        else:
            shows = lab == cls
            gone = removal(p) & shows
            gone[iy, ix] = True
            lab[gone] = np.where(under[gone] != cls, under[gone], IGNORE)


def cut_to(pred: Prediction, allowed: np.ndarray, seen: np.ndarray, family: str) -> Prediction:
    """``pred`` with its chosen mask cut to ``allowed`` as one more candidate, chosen, with its
    own low-res logits (the chain continues from what is shown); ``pred`` itself when the
    chosen mask lies inside ``allowed`` (reach.py's limit of a positive click)."""
    m = pred.mask(pred.best)
    cut = m & allowed
    if int(cut.sum()) == int(m.sum()):
        return pred
    n = pred.n
    low = surface.mask_input_logits(cut, seen, family)
    lows = pred.low_res if low is None else np.concatenate(
        [pred.low_res, low[None].astype(pred.low_res.dtype)], 0)
    return Prediction(None, np.append(pred.scores, 0.0), lows, n,
                      make=lambda i: cut if i == n else pred.mask(i), n=n + 1)
