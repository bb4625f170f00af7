"""Long hair: the hair-coloured surface connected to the scalp is Hair, down to the waist.

Hair falling over the shoulders and the back lies over the body's torso and arms, so the
per-triangle prior names it after the part under it: Upper_Clothing (something worn over the
torso). The colour cut (regions.py) cannot move it: the hair sheet is larger than the scalp it
grows from, so Hair is the minority of its own colour region. Here the scalp decides:

- the scalp hair is the Hair above the head joint outside the face front (what the head rules
  left; two heads, as with a child held, give two scalps of two colours);
- the garment colour is the dominant colour of the Upper_Clothing in front of the torso below
  the chest (where hair seldom falls);
- from the scalp, the hair grows over triangle edges of Lab distance < ``link`` onto
  Upper_Clothing triangles, and triangles the prior left undecided (a ponytail or a bun far off
  the body), that are of a natural hair colour (``natural_hair``), farther than ``garment_dE``
  from the garment colour, and above the pelvis (with no top to take a colour from: onto the
  undecided ones only).

Hair of the garment's colour (black hair on a black top) does not grow: colour cannot tell them
apart there, and calling a shirt hair costs more than the reverse. Except where the hair is a
mesh of its own (avatars model it so; a scan is one piece): a separate piece holding scalp hair
is hair wherever it has its scalp's colour. Deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C, IGNORE


@dataclass(frozen=True)
class HairParams:
    link: float = 10.0  # Lab distance across an edge that the hair still grows over
    garment_dE: float = 15.0  # a triangle this close to the garment's colour stays garment
    fill_iters: int = 2  # rounds of filling holes in the grown hair (see long_hair)
    piece_dE: float = 20.0  # a hair mesh of its own: this close to its scalp's colour is hair
    front: float = 0.3  # the face front (head radii in front of the head centre) is no scalp
    min_scalp: int = 30  # fewest scalp triangles to take a hair colour from
    min_garment: int = 30
    mode_dE: float = 15.0


def natural_hair(lab: np.ndarray) -> np.ndarray:
    """N bool: could these Lab colours be natural hair? Near-grey (chroma < 12: black, grey,
    white) or a brown/blonde/red hue (20..100 degrees) of chroma < 45. A blue, green, violet or
    vivid colour is not."""
    chroma = np.hypot(lab[:, 1], lab[:, 2])
    hue = np.degrees(np.arctan2(lab[:, 2], lab[:, 1])) % 360
    return (chroma < 12) | ((chroma < 45) & (hue >= 20) & (hue <= 100))


def long_hair(labels: np.ndarray, centre: np.ndarray, lab: np.ndarray, pairs: np.ndarray, body,
              params: HairParams | None = None, piece: np.ndarray | None = None) -> np.ndarray:
    """``labels`` (F uint8) with the long hair moved from Upper_Clothing to Hair (a copy).
    ``centre`` F×3 triangle centres, ``lab`` F×3 albedo in Lab, ``pairs`` the triangle graph
    (regions.triangle_edges), ``body`` the fitted body (joints, parts), ``piece`` the mesh
    pieces (regions.mesh_pieces) where the caller has them."""
    from .head import body_axes
    from .regions import grow_along_colour, mesh_pieces
    from .skin import dominant_colour

    p = params or HairParams()
    out = np.asarray(labels, np.uint8).copy()
    head, fwd, r = body_axes(body)
    rel = centre - head
    hair, upper = out == C["Hair"], out == C["Upper_Clothing"]
    scalp = hair & (rel[:, 1] > 0) & (rel @ fwd < p.front * r)
    joints = body.joints
    chest_y, pelvis = float(joints["chest"][1]), np.asarray(joints["pelvis"], np.float64)
    front_torso = upper & (centre[:, 1] < chest_y) & (centre[:, 1] > pelvis[1]) & ((centre - pelvis) @ fwd > 0)
    if scalp.sum() < p.min_scalp:
        return out
    # a hair mesh of its own (an avatar's): what of it has its scalp's colour is hair, whatever
    # the shirt's colour (the shirt is another mesh)
    piece = mesh_pieces(len(out), pairs) if piece is None else piece
    main = np.bincount(piece).argmax()  # the body's own surface (the largest piece)
    for k in np.unique(piece[scalp]):
        if k == main:
            continue
        own = piece == k
        colour = dominant_colour(lab[scalp & own], p.mode_dE, 5)
        out[own & upper & (np.linalg.norm(lab - colour, axis=1) < p.piece_dE)] = C["Hair"]
    upper = out == C["Upper_Clothing"]
    # a ponytail or a bun far off the body was left undecided (255): it grows like the rest
    can = (upper | (out == IGNORE)) & natural_hair(lab) & (centre[:, 1] > pelvis[1])
    if front_torso.sum() >= p.min_garment:
        garment_lab = dominant_colour(lab[front_torso], p.mode_dE, 5)
        can &= np.linalg.norm(lab - garment_lab, axis=1) > p.garment_dE
    else:
        can &= ~upper
    grown = grow_along_colour(scalp, can, lab, pairs, p.link, through=hair)  # the nape links them
    out[grown] = C["Hair"]
    # strands darker or lighter than the rest leave holes in what grew: a hair-coloured
    # Upper_Clothing triangle with at least two of its three edge neighbours grown is hair too
    near = upper & natural_hair(lab) & (centre[:, 1] > pelvis[1])
    for _ in range(p.fill_iters):
        h = (out == C["Hair"]).astype(np.int32)
        n_hair = np.bincount(pairs[:, 0], weights=h[pairs[:, 1]], minlength=len(out)) + \
            np.bincount(pairs[:, 1], weights=h[pairs[:, 0]], minlength=len(out))
        fill = near & (out == C["Upper_Clothing"]) & (n_hair >= 2)
        if not fill.any():
            break
        out[fill] = C["Hair"]
    return out
