"""Garment-aware prior: one Sapiens class per scan triangle from evidence real scans have.

The body prior alone calls a shirt "Torso". Here every scan triangle is decided as skin or
"something worn over the body" from two measurements, then named by the body part under it:

- offset: the signed distance from the triangle's centre to the nearest body surface point,
  along that point's body normal (clothes and hair stand off the body; skin lies on it);
- colour: the CIE Lab distance of the triangle's albedo to the subject's own skin colour,
  the dominant skin-coloured colour of the face front or of the hands and face lying on the
  body (skin.py).

Offsets count in units of at least three times the fit's own noise (the spread of offsets on
the hands, which are bare in nearly every scan), so an imperfect SMPL-X fit does not dress
bare skin. The two are summed into one score, smoothed over the mesh (face -> vertex -> face
averaging: a soft majority over neighbours), and a worn triangle becomes Upper_Clothing on the torso and
arms, Lower_Clothing on the legs, Left/Right_Shoe on the feet, Hair on the head above the neck,
Apparel on the hands; a skin triangle keeps the body part. Triangles far off the body (a held
object, a wide coat) are undecided (255).

That per-triangle answer is then moved onto the scan's own colour edges (``follow_colour``):
a graph cut on the triangle graph (regions.py, graphcut.py) puts the hem, the collar, the
hairline and the top of the shoe where the colour changes, a separate mesh piece that is mostly
one garment becomes that garment, undecided triangles join the class dominating their colour
region, and each shoe takes one side from the body. The head and hands are then decided by
region and position (``head_rules``, head.py): facial features are not Hair, glasses and
headwear are Apparel, a hand is Apparel only when it looks like a glove. A belt goes with the
trousers (``belts``, waist.py), boots grow from the foot up the shin (``boots``, feet.py) and
long hair from the scalp down the back (``long_hair``, hair.py), along the scan's colour. It never reads ground truth. What it
cannot know: docs/prelabel.md.

    face_classes = garment_prior(vertices, faces, face_albedo(surface), body)   # F uint8
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from hcdata.classes import CLASS_ID as C, IGNORE
from hcdata.geometry import sample_triangles, triangle_areas

from .skin import skin_colour


@dataclass(frozen=True)
class GarmentParams:
    """Thresholds in normalized units (the scan's longest half-extent = 1, so ~1.15 mm per
    0.001 on a 1.75 m person) and Lab units. Tuned on synthetic seeds 1..6 (bench/bench_prelabel.py),
    measured on others."""

    offset_scale: float = 0.004  # an offset this large counts as one unit of "worn" evidence
    colour_scale: float = 12.0  # a Lab distance this large to skin counts one unit
    threshold: float = 1.5  # summed evidence above this: worn
    far: float = 0.15  # farther off the body than this: undecided (not the body's)
    skin_offset: float = 0.004  # |offset| below this on hands/face: a skin colour sample
    grey_chroma: float = 6.0  # Lab chroma below this is less and less skin-like ...
    vivid_chroma: float = 40.0  # ... and above this (skin: ~8-35; a red dress: 60)
    grey_weight: float = 1.0  # ... up to this many units of worn evidence (chroma 0 or twice vivid)
    smooth_iters: int = 1
    noise_factor: float = 3.0  # offset unit >= this many times the fit's noise (fit_noise)
    majority_iters: int = 2  # then each face takes its neighbourhood's most common class
    n_body_samples: int = 200_000
    seed: int = 0
    follow_colour: bool = True  # move class boundaries onto the scan's colour edges (regions.py)
    head_rules: bool = True  # hair / face / headwear / glasses and gloves by region (head.py)
    long_hair: bool = True  # hair-coloured surface grown from the scalp down the back (hair.py)
    boots: bool = True  # footwear grown from the foot up the shin (feet.py; with follow_colour)
    belts: bool = True  # a band around the waist goes with the trousers (waist.py; with follow_colour)


_UPPER = ("Torso", "Left_Upper_Arm", "Right_Upper_Arm", "Left_Lower_Arm", "Right_Lower_Arm")
_LOWER = ("Left_Upper_Leg", "Right_Upper_Leg", "Left_Lower_Leg", "Right_Lower_Leg")


def _worn_class_table() -> np.ndarray:
    """Body part id -> the class of something worn over it."""
    t = np.full(256, IGNORE, np.uint8)
    for n in _UPPER:
        t[C[n]] = C["Upper_Clothing"]
    for n in _LOWER:
        t[C[n]] = C["Lower_Clothing"]
    t[C["Left_Foot"]], t[C["Right_Foot"]] = C["Left_Shoe"], C["Right_Shoe"]
    t[C["Left_Hand"]] = t[C["Right_Hand"]] = C["Apparel"]
    t[C["Face_Neck"]] = C["Hair"]  # below the neck joint: Upper_Clothing (a collar), see below
    return t


WORN_CLASS = _worn_class_table()
WORN_CLASSES = np.array([C[n] for n in ("Upper_Clothing", "Lower_Clothing", "Left_Shoe", "Right_Shoe",
                                        "Hair", "Apparel")], np.uint8)
SKIN_CLASSES = np.array(sorted({C[n] for n in _UPPER + _LOWER} | {C[n] for n in (
    "Face_Neck", "Left_Hand", "Right_Hand", "Left_Foot", "Right_Foot")}), np.uint8)


def face_albedo(surface) -> np.ndarray:
    """F×3 uint8 albedo at each triangle's centre (texture lookup, or mean vertex colour)."""
    f = surface.faces
    if surface.texture is not None and surface.uv is not None:
        uv = surface.uv[f].mean(1)
        th, tw = surface.texture.shape[:2]
        x = np.clip(((uv[:, 0] % 1.0) * tw).astype(np.int64), 0, tw - 1)
        y = np.clip(((1.0 - uv[:, 1] % 1.0) * th).astype(np.int64), 0, th - 1)
        return surface.texture[y, x]
    if surface.vertex_colors is not None:
        return np.round(surface.vertex_colors[f].astype(np.float32).mean(1)).astype(np.uint8)
    return np.full((len(f), 3), 180, np.uint8)


def _lab(rgb: np.ndarray) -> np.ndarray:
    x = (np.asarray(rgb, np.float32) / 255.0).reshape(-1, 1, 3)
    return cv2.cvtColor(x, cv2.COLOR_RGB2LAB).reshape(-1, 3)


def body_under(points: np.ndarray, body, p: GarmentParams) -> tuple[np.ndarray, np.ndarray]:
    """(signed offset along the body normal, body part id) of the nearest body surface point."""
    from scipy.spatial import cKDTree

    bv, bf = np.asarray(body.vertices, np.float64), np.asarray(body.faces, np.int64)
    tri = bv[bf]
    idx, w = sample_triangles(bv, bf, p.n_body_samples, np.random.default_rng(p.seed))
    pos = np.einsum("nk,nkd->nd", w, tri[idx])
    vn = np.zeros_like(bv)  # area-weighted vertex normals (body meshes are not split)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    for k in range(3):
        np.add.at(vn, bf[:, k], fn)
    nrm = np.einsum("nk,nkd->nd", w, vn[bf[idx]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    part = np.asarray(body.parts, np.uint8)[bf[idx, np.argmax(w, 1)]]
    _, j = cKDTree(pos).query(points, k=1)
    offset = np.einsum("nd,nd->n", points - pos[j], nrm[j])
    return offset, part[j]


def _smooth_faces(values: np.ndarray, faces: np.ndarray, iters: int) -> np.ndarray:
    """Average a per-face field face -> vertex -> face ``iters`` times (welded faces)."""
    from scipy import sparse

    nv = int(faces.max()) + 1
    F = len(faces)
    inc = sparse.csr_matrix((np.ones(3 * F), (np.repeat(np.arange(F), 3), faces.ravel())), shape=(F, nv))
    deg = np.maximum(np.asarray(inc.sum(0)).ravel(), 1)
    for _ in range(iters):
        values = inc @ ((inc.T @ values) / deg) / 3.0
    return values


def majority_filter(labels: np.ndarray, faces: np.ndarray, iters: int) -> np.ndarray:
    """Each face takes the most common class among the faces sharing a vertex with it (area
    ignored; ties keep the lower id): removes specks of a few triangles, keeps regions."""
    from scipy import sparse

    if iters <= 0:
        return labels
    nv = int(faces.max()) + 1
    F = len(faces)
    inc = sparse.csr_matrix((np.ones(3 * F, np.float32), (np.repeat(np.arange(F), 3), faces.ravel())), shape=(F, nv))
    for _ in range(iters):
        classes, idx = np.unique(labels, return_inverse=True)
        onehot = np.zeros((F, len(classes)), np.float32)  # dense: K is a handful of classes
        onehot[np.arange(F), idx] = 1.0
        votes = inc @ (inc.T @ onehot)  # F×K: corner-weighted counts over the one-ring
        labels = classes[votes.argmax(1)]
    return labels


def fit_noise(offset: np.ndarray, part: np.ndarray) -> float:
    """How far off the body fit is where the scan is bare: a robust spread (1.4826 · MAD) of
    the hands' offsets (hands are bare in nearly every scan). 0 when too few hand triangles."""
    hands = np.isin(part, [C["Left_Hand"], C["Right_Hand"]])
    if hands.sum() < 50:
        return 0.0
    o = offset[hands]
    return float(1.4826 * np.median(np.abs(o - np.median(o))))


def left_axis(body) -> np.ndarray:
    """The body's right-to-left unit axis: the mean of its Left_* part vertices minus the Right_*."""
    bv, parts = np.asarray(body.vertices, np.float64), np.asarray(body.parts)
    left = np.isin(parts, [C[n] for n in ("Left_Upper_Arm", "Left_Upper_Leg", "Left_Lower_Leg")])
    right = np.isin(parts, [C[n] for n in ("Right_Upper_Arm", "Right_Upper_Leg", "Right_Lower_Leg")])
    if not left.any() or not right.any():
        return np.array([1.0, 0.0, 0.0])
    d = bv[left].mean(0) - bv[right].mean(0)
    return d / max(np.linalg.norm(d), 1e-12)


def garment_prior(vertices: np.ndarray, faces: np.ndarray, albedo: np.ndarray, body,
                  welded_faces: np.ndarray | None = None, params: GarmentParams | None = None,
                  details: dict | None = None) -> np.ndarray:
    """F uint8 class ids for the scan triangles (255 = undecided); ``body`` in the scan's units
    (both normalized at render time). ``details`` (a dict) receives the evidence per face."""
    p = params or GarmentParams()
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    centre = v[f].mean(1)
    offset, part = body_under(centre, body, p)
    lab = _lab(albedo)
    noise = fit_noise(offset, part)
    p_eff = replace(p, offset_scale=max(p.offset_scale, p.noise_factor * noise),
                    skin_offset=max(p.skin_offset, 2.0 * noise))
    skin_lab = skin_colour(lab, offset, part, centre, body, p_eff.skin_offset)
    colour = np.linalg.norm(lab - skin_lab, axis=1)
    score = np.clip(offset / p_eff.offset_scale, -2.0, 4.0) + np.clip(colour / p.colour_scale, 0.0, 4.0)
    # skin always has some red and yellow, never vivid colour: a grey, black or white triangle,
    # and a saturated one, is worn evidence (up to ``grey_weight`` units)
    chroma = np.hypot(lab[:, 1], lab[:, 2])
    score += p.grey_weight * np.clip(np.maximum(1.0 - chroma / p.grey_chroma,
                                                (chroma - p.vivid_chroma) / p.vivid_chroma), 0.0, 1.0)
    score = _smooth_faces(score, f if welded_faces is None else welded_faces, p.smooth_iters)
    worn = score > p.threshold
    out = np.where(worn, WORN_CLASS[part], part).astype(np.uint8)
    collar = worn & (part == C["Face_Neck"]) & (centre[:, 1] < body.joints["neck"][1])
    out[collar] = C["Upper_Clothing"]
    out[offset > p.far] = IGNORE
    wf = f if welded_faces is None else np.asarray(welded_faces, np.int64)
    out = majority_filter(out, wf, p.majority_iters)
    wv = np.zeros((int(wf.max()) + 1, 3))  # welded vertex positions: wv[wf] == v[f]
    wv[wf.ravel()] = v[f].reshape(-1, 3)
    from .regions import decide_pieces, follow_colour, mesh_pieces, shoe_sides, triangle_edges

    edges = triangle_edges(wf, wv)  # the triangle graph and its pieces, shared by the steps below
    pairs = edges[0]
    piece = mesh_pieces(len(wf), pairs)
    if p.follow_colour:
        classes = np.unique(out)
        skin = np.isin(classes, SKIN_CLASSES)
        out = follow_colour(out, wv, wf, lab, np.abs(score - p.threshold), skin[:, None] != skin[None, :],
                            edges=edges, piece=piece)
        area = triangle_areas(wv, wf)
        out = decide_pieces(out, pairs, area, WORN_CLASSES, piece=piece)
        if p.belts:
            from .waist import belts

            out = belts(out, centre, lab, pairs, area, piece, body)
        if p.boots:
            from .feet import tall_boots

            out = tall_boots(out, lab, part, pairs, area, piece)
        out = shoe_sides(out, centre, pairs, np.asarray(body.joints["pelvis"], np.float64), left_axis(body))
    if p.head_rules:
        from .head import head_and_hands

        out = head_and_hands(out, wv, wf, lab, offset, part, skin_lab, body, p_eff, pairs=pairs, piece=piece)
    if p.long_hair:
        from .hair import long_hair

        out = long_hair(out, centre, lab, pairs, body, piece=piece)
    if details is not None:
        details.update(offset=offset, part=part, colour=colour, score=score, skin_lab=skin_lab)
    return out
