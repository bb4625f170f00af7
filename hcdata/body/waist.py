"""Belts: a band around the waist between the top and the trousers goes with the trousers.

A belt (or a waistband of its own colour) lies over the body's torso, so the per-triangle prior
and the colour cut call it Upper_Clothing. Sapiens' 28 classes have no belt; a belt belongs to
the trousers it holds up (the devdata avatars model it in the trousers' mesh). A colour region
(triangles linked by Lab steps < ``link``, over Upper/Lower_Clothing only) or a separate mesh
piece is a belt when it:

- holds some Upper_Clothing and lies next to Lower_Clothing (within ``touch`` of it),
- is a narrow band: its height (5th to 95th percentile) at most ``max_height``,
- wraps the body: its triangles cover at least ``wrap`` of the directions around the body's
  vertical axis through the pelvis (in 10° sectors),
- lies near the waist: its median height within ``reach`` of the pelvis joint's,
- is small: under ``max_share`` of the scan's area,
- and its colour is not seen on the Upper_Clothing away from the waist (at least ``elsewhere``
  of its area within ``distinct`` of it: the top's own hem band; a shirt's tail under a
  sweater, with its collar and cuffs showing).

It then becomes Lower_Clothing, all of it. Deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C


@dataclass(frozen=True)
class WaistParams:
    link: float = 10.0
    max_height: float = 0.08  # normalized units (~7 cm at 1.75 m)
    wrap: float = 0.6  # share of the 36 sectors around the body
    reach: float = 0.25  # median height within this of the pelvis joint's
    max_share: float = 0.05
    touch: float = 0.05  # lies within this of Lower_Clothing
    distinct: float = 15.0  # Lab distance still "its colour"
    elsewhere: float = 0.2  # Upper_Clothing of its colour away from the waist, this share of its area: not a belt


def belts(labels: np.ndarray, centre: np.ndarray, lab: np.ndarray, pairs: np.ndarray, area: np.ndarray,
          piece: np.ndarray, body, params: WaistParams | None = None) -> np.ndarray:
    """``labels`` (F uint8) with belts moved from Upper_Clothing to Lower_Clothing (a copy)."""
    from scipy.spatial import cKDTree

    from .regions import colour_regions
    from .skin import dominant_colour

    p = params or WaistParams()
    out = np.asarray(labels, np.uint8).copy()
    upper, lower = out == C["Upper_Clothing"], out == C["Lower_Clothing"]
    if not upper.any() or not lower.any():
        return out
    worn = upper | lower
    keep = worn[pairs[:, 0]] & worn[pairs[:, 1]] & (piece[pairs[:, 0]] == piece[pairs[:, 1]])
    region = colour_regions(len(out), pairs[keep], lab, p.link)
    pelvis = np.asarray(body.joints["pelvis"], np.float64)
    sector = (np.floor((np.degrees(np.arctan2(centre[:, 0] - pelvis[0], centre[:, 2] - pelvis[2])) + 180.0)
                       / 10.0).astype(np.int64)) % 36
    near_pelvis = upper & (np.abs(centre[:, 1] - pelvis[1]) < p.reach + p.max_height)
    total = float(area.sum())
    away = upper & (np.abs(centre[:, 1] - pelvis[1]) > p.reach + p.max_height)
    lower_tree = None
    for k in np.unique(region[near_pelvis]):
        m = (region == k) & worn
        if not (m & upper).any() or area[m].sum() > p.max_share * total:
            continue
        y = centre[m, 1]
        lo, hi = np.percentile(y, [5, 95])
        if hi - lo > p.max_height or abs(float(np.median(y)) - pelvis[1]) > p.reach:
            continue
        if len(np.unique(sector[m])) < p.wrap * 36:
            continue
        colour = dominant_colour(lab[m], 15.0, 5)
        like = away & (np.linalg.norm(lab - colour, axis=1) < p.distinct)
        if area[like].sum() >= p.elsewhere * area[m].sum():
            continue  # the top's own hem band, or a layer seen elsewhere (a shirt's tail)
        if lower_tree is None:
            lower_tree = cKDTree(centre[lower])
        d, _ = lower_tree.query(centre[m], k=1)
        if d.min() > p.touch:
            continue
        out[m] = C["Lower_Clothing"]
    return out
