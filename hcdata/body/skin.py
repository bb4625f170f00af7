"""The subject's own skin colour, from where skin is most likely on a fitted scan.

The garment prior (garment.py) calls a triangle worn when its albedo is far from this colour,
so a wrong skin colour dresses bare skin or undresses a garment everywhere at once. Real scans
break the simple estimate (the median colour of the hands and face lying on the body):

- hands carry something (a child, a bag) or sit in pockets, and a loose fit inflates the
  "on the body" tolerance until the dark hair around the face counts as face;
- long hair or a hood covers most of the body's Face_Neck part, so the median is the hair's.

So the candidates are tried in order, each reduced to its dominant colour (a median that
re-centres on the triangles within ``mode_dE`` of itself: glasses, eyebrows and lips on the
face do not pull it), and the first one that is skin-coloured (chromatic: black, grey and white
cloth and hair are not; every skin tone has some red and yellow) wins:

1. the face front: the body's Face_Neck triangles in front of the head centre at eye-to-mouth
   height (hair frames a face, it rarely covers its front), whatever their offset;
2. the hands and face lying on the body (the older estimate);
3. the triangles lying closest to the body (a scan with no face or hands in view).

When none is skin-coloured (a full-face helmet and gloves), the first candidate's colour is used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C


@dataclass(frozen=True)
class SkinParams:
    front: float = 0.3  # face front: this many head radii in front of the head centre
    half_height: float = 0.5  # ... and within this many head radii above or below it
    mode_dE: float = 15.0  # the dominant colour: the median of the triangles this close to it
    mode_iters: int = 5
    min_chroma: float = 6.0  # Lab chroma of the least colourful skin (black cloth: ~2-4)
    min_L: float = 12.0  # darker than this is a shadow or black, not skin
    min_n: int = 20  # fewest triangles for a candidate set


def dominant_colour(lab: np.ndarray, dE: float, iters: int, start: np.ndarray | None = None) -> np.ndarray:
    """The colour most of ``lab`` (N×3) clusters around: from the median (or ``start``),
    re-take the median of the colours within ``dE`` of the estimate (a robust mode: a
    minority of other colours, however far, does not move it)."""
    m = np.median(lab, axis=0) if start is None else np.asarray(start, np.float64)
    for _ in range(iters):
        near = np.linalg.norm(lab - m, axis=1) < dE
        if near.sum() == 0:
            break
        m_new = np.median(lab[near], axis=0)
        if np.allclose(m_new, m):
            break
        m = m_new
    return m


def skin_coloured(lab: np.ndarray, p: SkinParams | None = None):
    """Could this Lab colour (3,) -> bool, or these (N×3) -> N bool, be skin? Light enough,
    chromatic, of a red-to-yellow hue."""
    p = p or SkinParams()
    x = np.asarray(lab, np.float64)
    one = x.ndim == 1
    x = x.reshape(-1, 3)
    hue = np.degrees(np.arctan2(x[:, 2], x[:, 1])) % 360
    ok = (x[:, 0] >= p.min_L) & (np.hypot(x[:, 1], x[:, 2]) >= p.min_chroma) & ((hue <= 100) | (hue >= 345))
    return bool(ok[0]) if one else ok


def face_front(centre: np.ndarray, part: np.ndarray, body, p: SkinParams | None = None) -> np.ndarray:
    """F bool: scan triangles over the body's face front (see the module docstring)."""
    from .head import body_axes

    p = p or SkinParams()
    head, fwd, r = body_axes(body)
    rel = centre - head
    return (part == C["Face_Neck"]) & (rel @ fwd > p.front * r) & (np.abs(rel[:, 1]) < p.half_height * r)


def skin_colour(lab: np.ndarray, offset: np.ndarray, part: np.ndarray, centre: np.ndarray, body,
                skin_offset: float, p: SkinParams | None = None) -> np.ndarray:
    """Lab of the subject's skin (see the module docstring). ``offset``/``part``: each
    triangle's signed distance to the body and the body part under it (garment.body_under);
    ``skin_offset``: |offset| below which a hand or face triangle lies on the body."""
    p = p or SkinParams()
    on_body = np.isin(part, [C["Left_Hand"], C["Right_Hand"], C["Face_Neck"]]) & (np.abs(offset) < skin_offset)
    closest = np.abs(offset) <= np.percentile(np.abs(offset), 10)
    front = face_front(centre, part, body, p)
    first = None
    for sel in (front, on_body, closest):
        if sel.sum() < p.min_n:
            continue
        colour = dominant_colour(lab[sel], p.mode_dE, p.mode_iters)
        if skin_coloured(colour, p):
            return colour
        first = colour if first is None else first
    return first if first is not None else dominant_colour(lab, p.mode_dE, p.mode_iters)
