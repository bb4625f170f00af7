"""The head and the hands decided by colour region and position on the body.

Rules on the labels the colour cut left (hcdata.body.regions), all from evidence a scan with a
body fit has (the body's parts, its head joint and left-right axis, the scan's albedo):

- **Face zone**: the front of the head below the hairline: in front of the head centre by
  ``front`` head radii, below ``hairline`` of the way from the head joint to the top of the
  body's head, within ``face_half_width`` radii of the middle (hair falling beside the face,
  and a beard along the jaw, are outside it).
- **The hair**: colour regions are the Hair triangles linked by edges of Lab distance <
  ``link`` (a gradient stays one region, a cap's edge splits it). The hair is the region
  holding most Hair triangles outside the face zone in a band around the head joint (the nape
  and sides: under a cap or a helmet it is still hair); its median Lab is the hair colour.
- **Facial features**: a face-zone triangle called Hair outside the hair's region is a feature
  (eyebrows, lips, a painted beard) when it lies on the skin or has the skin's colour ->
  Face_Neck. Off the skin, by connected piece: wider than ``glasses_width`` head radii, its mean
  not below ``glasses_drop`` radii under the head joint, and not a blend of hair and skin
  colour (farther than ``blend_dE`` from the Lab segment between them: a soft hairline is a
  blend) -> glasses (Apparel); hair-coloured and at
  least ``beard_min`` of the head -> a beard (Hair); else a feature such as an eye -> Face_Neck.
- **Headwear, collars**: Hair triangles outside the hair's region and farther than ``hair_dE``
  from the hair colour, joined by adjacency into regions of at least ``min_region`` of the head
  (a patterned visor is many colours). Above the head joint less ``glasses_drop`` radii, with
  a median colour outside the natural hair gamut (``hair_gamut``: a blue visor, a red cap;
  ombre or streaked hair stays Hair), or covering most of the crown in a colour sharply unlike
  the nape's hair (a black cap on brown hair), or joined to glasses found in the face zone ->
  Apparel.
  Below it, smaller than the hair and continuing the colour of the Upper_Clothing it touches
  -> Upper_Clothing (a collar, a hood). Else it stays Hair.
- **Hands**: a hand's Apparel (a glove) is kept only where it covers at least ``glove_share``
  of that hand and its median colour is farther than ``glove_dE`` from the skin colour;
  otherwise the hand's triangles go back to the hand (a hand in a pocket, a dark fingertip) and
  the forearm's, judged with it, become the sleeve (Upper_Clothing).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcdata.classes import CLASS_ID as C


@dataclass(frozen=True)
class HeadParams:
    hairline: float = 0.6  # the face zone ends this share of the way from head joint to head top
    front: float = 0.25  # ... and starts this many head radii in front of it
    face_half_width: float = 0.65  # ... no farther than this many head radii to either side
    hair_dE: float = 18.0  # Lab distance from the hair colour still called hair-coloured
    link: float = 10.0  # Lab distance that still links two triangles into one colour region
    min_region: float = 0.02  # headwear regions smaller than this share of the head stay Hair
    glove_share: float = 0.4
    glove_dE: float = 20.0
    min_ref: int = 30  # fewest triangles for the nape/sides hair colour reference
    nape_top: float = 0.2  # the nape/sides band: from this many head radii above the head joint
    nape_bottom: float = 0.6  # ... to this many below (a collar lies lower, a cap higher)
    skin_dE: float = 18.0  # a face-zone triangle this close to the skin colour is face
    glasses_width: float = 0.9  # glasses span both eyes: this many head radii across
    blend_dE: float = 10.0  # a piece within this of the hair-skin blends is a hairline, not glasses
    beard_min: float = 0.02  # a beard standing off the skin covers at least this share of the head
    glasses_drop: float = 0.3  # headwear/glasses regions lie mostly above head joint - this * radius
    eye_height: float = 0.25  # the eyes lie this share of the way from the head joint to the top
    glasses_eye: float = 0.1  # a piece centred this close to it (same units) is at eye level
    crown: float = 0.75  # the crown: above this share of the way from the head joint to the top
    crown_share: float = 0.5  # headwear in a hair colour covers this share of the crown's Hair ...
    crown_dE: float = 27.0  # ... and lies this far from the hair's colour
    jaw_front: float = -0.5  # the jaw: below the head joint, this many radii in front of its centre


def _components(n: int, pairs: np.ndarray, keep_edge: np.ndarray) -> np.ndarray:
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    e = pairs[keep_edge]
    g = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def hair_gamut(lab: np.ndarray) -> bool:
    """Could this Lab colour be natural hair? (hair.natural_hair for one colour)"""
    from .hair import natural_hair

    return bool(natural_hair(np.asarray(lab, np.float64).reshape(1, 3))[0])


def _touches_like(m: np.ndarray, cls: int, labels: np.ndarray, lab: np.ndarray, pairs: np.ndarray,
                  dE: float) -> bool:
    """Does the triangle set ``m`` share an edge with triangles of ``cls`` whose median colour is
    within ``dE`` of its own (a collar continuing the shirt)?"""
    inside = np.zeros(len(labels), bool)
    inside[m] = True
    a, b = inside[pairs[:, 0]], inside[pairs[:, 1]]
    nb = np.concatenate([pairs[a & ~b, 1], pairs[b & ~a, 0]])
    nb = nb[labels[nb] == cls]
    if len(nb) == 0:
        return False
    return bool(np.linalg.norm(np.median(lab[m], axis=0) - np.median(lab[nb], axis=0)) < dE)


def _segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Lab distance from colour x to the segment a-b (the blends of two colours)."""
    d = b - a
    t = float(np.clip(np.dot(x - a, d) / max(float(np.dot(d, d)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(x - (a + t * d)))


def up_axis() -> np.ndarray:
    return np.array([0.0, 1.0, 0.0])


def body_axes(body) -> tuple[np.ndarray, np.ndarray, float]:
    """(head centre, forward unit vector, head radius) from the body's parts and joints: the head
    joint's height, the centre across of the body's head above it."""
    from .garment import left_axis

    bv = np.asarray(body.vertices, np.float64)
    parts = np.asarray(body.parts)
    lr = left_axis(body)
    up = np.array([0.0, 1.0, 0.0])
    fwd = np.cross(lr, up)
    fwd /= max(np.linalg.norm(fwd), 1e-12)
    head = np.asarray(body.joints["head"], np.float64).copy()
    neck = np.asarray(body.joints["neck"], np.float64)
    hv = bv[(parts == C["Face_Neck"]) & (bv[:, 1] > head[1])]
    if len(hv):  # the skull's centre across (x, z): the head joint may sit forward, in the face
        head[[0, 2]] = hv[:, [0, 2]].mean(0)
        radius = float(np.median(np.linalg.norm((hv - head)[:, [0, 2]], axis=1)))
    else:
        radius = float(np.linalg.norm(head - neck))
    return head, fwd, max(radius, 1e-6)


def head_and_hands(labels: np.ndarray, vertices: np.ndarray, faces: np.ndarray, lab: np.ndarray,
                   offset: np.ndarray, part: np.ndarray, skin_lab: np.ndarray, body, gp,
                   params: HeadParams | None = None, pairs: np.ndarray | None = None,
                   piece: np.ndarray | None = None) -> np.ndarray:
    """The rules above applied to F uint8 ``labels`` (a copy is returned). ``gp`` carries the
    prior's effective ``offset_scale`` and ``skin_offset`` (GarmentParams after the fit noise).
    ``pairs`` (regions.triangle_edges) and ``piece`` (regions.mesh_pieces) where the caller has
    them."""
    from .regions import mesh_pieces, triangle_edges

    hp = params or HeadParams()
    out = np.asarray(labels, np.uint8).copy()
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    centre = v[f].mean(1)
    if pairs is None:
        pairs, _ = triangle_edges(f, v)
    head, fwd, r = body_axes(body)
    rel = centre - head
    on_head = (part == C["Face_Neck"]) & (centre[:, 1] > np.asarray(body.joints["neck"])[1])
    top = float(np.asarray(body.vertices)[:, 1].max()) - head[1]
    across = np.abs(rel @ np.cross(up_axis(), fwd))
    face_zone = (on_head & (rel @ fwd > hp.front * r) & (rel[:, 1] < hp.hairline * top)
                 & (across < hp.face_half_width * r))
    hair = out == C["Hair"]
    on_skin = offset < max(gp.skin_offset, 0.5 * gp.offset_scale)
    dE = np.linalg.norm(lab[pairs[:, 0]] - lab[pairs[:, 1]], axis=1)
    comp = _components(len(f), pairs, hair[pairs[:, 0]] & hair[pairs[:, 1]] & (dE < hp.link))
    # the hair itself: the colour region holding most hair outside the face zone below the head
    # joint (the nape and sides, still hair under a cap or a helmet), else outside the face zone
    ref = hair & ~face_zone & (rel[:, 1] < hp.nape_top * r) & (rel[:, 1] > -hp.nape_bottom * r)
    if ref.sum() < hp.min_ref:
        ref = hair & ~face_zone
    if ref.sum() >= hp.min_ref:
        ref_comp = np.bincount(comp[ref]).argmax()
        ref_n = int((hair & (comp == ref_comp)).sum())
        hair_lab = np.median(lab[hair & (comp == ref_comp)], axis=0)
        hair_like = np.linalg.norm(lab - hair_lab, axis=1) < hp.hair_dE
        feat = hair & face_zone & (comp != ref_comp)
        skin_like = np.linalg.norm(lab - skin_lab, axis=1) < hp.skin_dE
        # glasses first, by connected piece of the Hair-called surface on the head outside the
        # hair's region, measured whole (frame and temples beyond the face zone): off the skin,
        # or of a colour skin cannot have (a black frame within a loose fit's tolerance of the
        # face; not lips or brown brows lying on it); wide across the eyes, and at eye level in
        # a colour skin cannot have, or not a blend of hair and skin colour (a soft hairline)
        from .skin import skin_coloured

        lr = np.cross(up_axis(), fwd)
        cand = on_head & hair & (comp != ref_comp) & ~skin_like & (~on_skin | ~skin_coloured(lab))
        cc = _components(len(f), pairs, cand[pairs[:, 0]] & cand[pairs[:, 1]])
        idx = np.flatnonzero(cand)
        for c in np.unique(cc[idx[feat[idx]]]):
            m_all = idx[cc[idx] == c]
            width = np.ptp(rel[m_all] @ lr) / r
            height = rel[m_all, 1].mean()
            blend = _segment_distance(np.median(lab[m_all], axis=0), hair_lab, skin_lab) < hp.blend_dE
            eye_level = abs(height / max(top, 1e-9) - hp.eye_height) < hp.glasses_eye
            eye_level &= not skin_coloured(np.median(lab[m_all], axis=0))  # not a shaded cheek or ear
            if width >= hp.glasses_width and height > -hp.glasses_drop * r and (eye_level or not blend):
                out[m_all] = C["Apparel"]
        # ... and the frame where it lies within the fit's tolerance of the face: the Hair-called
        # surface of the glasses' colour joined to them (a loose fit cannot tell a frame 1 cm
        # off the face from the face)
        specs = on_head & (out == C["Apparel"])
        if specs.any():
            join = specs | (on_head & (out == C["Hair"]) & (comp != ref_comp) & ~skin_like)
            cc = _components(len(f), pairs, join[pairs[:, 0]] & join[pairs[:, 1]] & (dE < hp.link))
            out[join & np.isin(cc, np.unique(cc[specs]))] = C["Apparel"]
        feat &= out == C["Hair"]
        out[feat & (on_skin | skin_like)] = C["Face_Neck"]  # eyebrows, lips, a painted beard
        # a beard painted on the skin along the jaw (outside the face zone): face, while a
        # beard standing off the skin, or modelled as a mesh of its own, stays Hair; the nape
        # (behind the head centre) is not jaw
        jaw = on_head & (rel @ fwd > hp.jaw_front * r) & (rel[:, 1] < 0) & hair & on_skin
        face_skin = face_zone & (out == C["Face_Neck"])
        if jaw.any() and face_skin.any():
            piece = mesh_pieces(len(f), pairs) if piece is None else piece
            out[jaw & (piece == np.bincount(piece[face_skin]).argmax())] = C["Face_Neck"]
        # the rest of the face zone standing off the skin, by connected piece: hair-coloured and
        # big enough = a beard; else a facial feature (an eye)
        rest = feat & ~(on_skin | skin_like)
        cc = _components(len(f), pairs, rest[pairs[:, 0]] & rest[pairs[:, 1]])
        idx = np.flatnonzero(rest)
        for c in np.unique(cc[idx]):
            m = idx[cc[idx] == c]
            if not (hair_like[m].mean() > 0.5 and len(m) >= hp.beard_min * max(int(on_head.sum()), 1)):
                out[m] = C["Face_Neck"]
        # other regions on the head that are not hair-coloured (triangle by triangle, then joined
        # by adjacency: a patterned visor is many colours): headwear and glasses above the head
        # joint, a collar or a hood below it
        head_n = max(int(on_head.sum()), 1)
        far = (out == C["Hair"]) & (comp != ref_comp) & ~hair_like
        high = rel[:, 1] > -hp.glasses_drop * r
        crown = on_head & (out == C["Hair"]) & (rel[:, 1] > hp.crown * top)
        glasses = on_head & (out == C["Apparel"])  # the glasses found above join their frame
        for sel in ((far | glasses) & high, far & ~high):
            keep = sel[pairs[:, 0]] & sel[pairs[:, 1]]
            cc = _components(len(f), pairs, keep)
            idx = np.flatnonzero(sel)
            for c in np.unique(cc[idx]):
                m = idx[cc[idx] == c]
                if len(m) < hp.min_region * head_n and not glasses[m].any():
                    continue
                if high[m[0]]:
                    colour = np.median(lab[m], axis=0)
                    # a cap or a helmet in a hair colour: most of the crown, sharply unlike the
                    # hair at the nape (hair does not change colour at an edge)
                    cap = (crown[m].sum() >= hp.crown_share * max(int(crown.sum()), 1)
                           and np.linalg.norm(colour - hair_lab) > hp.crown_dE)
                    if glasses[m].any() or not hair_gamut(colour) or cap:
                        out[m] = C["Apparel"]
                elif len(m) < ref_n and _touches_like(m, C["Upper_Clothing"], out, lab, pairs, hp.hair_dE):
                    out[m] = C["Upper_Clothing"]
    for side in ("Left", "Right"):
        hand = side + "_Hand"
        on = part == C[hand]
        # the colour cut may have grown a glove up the wrist: the forearm's Apparel goes with it
        glove = np.isin(part, [C[hand], C[side + "_Lower_Arm"]]) & (out == C["Apparel"])
        if not glove.any():
            continue
        share = glove.sum() / max(on.sum(), 1)
        dE = np.linalg.norm(np.median(lab[glove], axis=0) - skin_lab)
        if share < hp.glove_share or dE < hp.glove_dE:
            out[glove & on] = C[hand]
            out[glove & ~on] = C["Upper_Clothing"]  # worn on the forearm: a sleeve
    return out
