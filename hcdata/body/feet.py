"""Boots: the footwear grown from the foot up the shin, on the scan's own colour.

The per-triangle prior calls footwear Left/Right_Shoe only over the body's feet; the shaft of a
boot lies over the lower leg, so it is named Lower_Clothing (something worn over the leg), and
the colour cut (regions.py) cannot move a boundary 20 cm. Here the shoe decides, below the
knee only (the body part under a triangle says so, in any pose):

- a separate mesh piece (an avatar's boot) holding shoe triangles and lying over the lower legs
  and feet is footwear, all of it; so is a piece over the shins without shoe triangles (a
  boot's shaft or laces modelled apart) in the footwear's colour, not the trousers';
- on one-piece scans, the shoe grows over triangle edges of Lab distance < ``link`` onto the
  Lower_Clothing over the lower legs that is farther than ``garment_dE`` from the trousers'
  dominant colour (taken over the thighs): a boot of another colour than the trousers.

Left and right are set afterwards, one side per connected shoe (regions.shoe_sides).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C

SHIN = np.array([C[n] for n in ("Left_Lower_Leg", "Right_Lower_Leg", "Left_Foot", "Right_Foot")], np.uint8)
THIGH = np.array([C["Left_Upper_Leg"], C["Right_Upper_Leg"]], np.uint8)


@dataclass(frozen=True)
class FeetParams:
    link: float = 10.0  # Lab distance across an edge that the boot still grows over
    garment_dE: float = 15.0  # this close to the trousers' colour stays trousers
    shin_share: float = 0.95  # a boot piece lies over the shins and feet for this share of its area
    min_trousers: int = 30  # fewest thigh triangles of Lower_Clothing for a trousers colour
    mode_dE: float = 15.0


def tall_boots(labels: np.ndarray, lab: np.ndarray, part: np.ndarray, pairs: np.ndarray,
               area: np.ndarray, piece: np.ndarray, params: FeetParams | None = None) -> np.ndarray:
    """``labels`` (F uint8) with boot shafts moved from Lower_Clothing to a shoe class (a copy;
    the side is regions.shoe_sides's to set). ``part``: the body part under each triangle
    (garment.body_under), ``piece``: regions.mesh_pieces."""
    from .regions import grow_along_colour
    from .skin import dominant_colour

    p = params or FeetParams()
    out = np.asarray(labels, np.uint8).copy()
    shoe = (out == C["Left_Shoe"]) | (out == C["Right_Shoe"])
    if not shoe.any():
        return out
    lower = out == C["Lower_Clothing"]
    shin = np.isin(part, SHIN)
    main = np.bincount(piece).argmax()  # the body's own surface (the piece of most triangles)
    for k in np.unique(piece[shoe]):
        own = piece == k
        if k != main and area[own & shin].sum() >= p.shin_share * area[own].sum():
            out[own & lower] = C["Left_Shoe"]
    shoe = (out == C["Left_Shoe"]) | (out == C["Right_Shoe"])
    lower = out == C["Lower_Clothing"]
    thigh = lower & np.isin(part, THIGH)
    if thigh.sum() < p.min_trousers:
        return out
    trousers = dominant_colour(lab[thigh], p.mode_dE, 5)
    footwear = dominant_colour(lab[shoe], p.mode_dE, 5)
    # the rest of a boot modelled in pieces (shaft, laces): pieces over the shins in the
    # footwear's colour, not the trousers'
    if np.linalg.norm(footwear - trousers) > p.garment_dE:
        for k in np.unique(piece[lower & shin]):
            own = piece == k
            if k == main or area[own & shin].sum() < p.shin_share * area[own].sum():
                continue
            colour = dominant_colour(lab[own], p.mode_dE, 5)
            if np.linalg.norm(colour - footwear) < p.garment_dE < np.linalg.norm(colour - trousers):
                out[own & lower] = C["Left_Shoe"]
        lower = out == C["Lower_Clothing"]
    can = lower & shin & (np.linalg.norm(lab - trousers, axis=1) > p.garment_dE)
    out[grow_along_colour(shoe, can, lab, pairs, p.link)] = C["Left_Shoe"]
    return out
