"""The subject's skin colour (hcdata.body.skin) and long hair grown from the scalp (hair.py),
on hand-made colours and the SMPL template dressed by hand."""
from __future__ import annotations

import numpy as np
import pytest

from hcdata.body.garment import GarmentParams, _lab, body_under, garment_prior
from hcdata.body.head import body_axes
from hcdata.body.skin import dominant_colour, skin_colour, skin_coloured
from hcdata.classes import CLASS_ID as C

from test_prelabel import _face_mode, _template_body, _vertex_normals


def _lab1(rgb) -> np.ndarray:
    return _lab(np.array([rgb], np.uint8))[0]


def test_dominant_colour_by_hand():
    # 30 % skin, 25 % dark hair, 25 % a green and 20 % a blue far from both: the plain median
    # is (65, 5, 15) (L between the green and the skin, a of the hair), the mean is farther
    # still; the mode is the skin colour exactly
    a, b, c, d = (70.0, 15.0, 15.0), (20.0, 5.0, 5.0), (60.0, -30.0, 40.0), (90.0, 0.0, -40.0)
    lab = np.array([a] * 30 + [b] * 25 + [c] * 25 + [d] * 20)
    assert np.allclose(np.median(lab, axis=0), (65, 5, 15))
    assert np.allclose(dominant_colour(lab, 15.0, 5), a)
    # a start point picks the cluster it lies in
    assert np.allclose(dominant_colour(lab, 15.0, 5, start=(22, 4, 6)), b)


@pytest.mark.parametrize("rgb, want", [
    ((240, 210, 190), True), ((200, 150, 120), True), ((90, 60, 45), True), ((60, 40, 30), True),
    ((25, 25, 28), False),  # black cloth
    ((235, 235, 235), False), ((128, 128, 128), False),  # white shirt, grey
    ((70, 90, 140), False), ((30, 160, 60), False),  # denim, green
    ((12, 8, 6), False),  # near black: darker than any skin under a scan's light
])
def test_skin_coloured(rgb, want):
    assert skin_coloured(_lab1(rgb)) == want


SKIN = (205, 160, 130)
BLACK = (24, 22, 26)


def _covered():
    """The template body as a scan: black tight trousers and top (on the body), black hair
    lying on the whole head but the face front, black gloves; only the face front is bare."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    head, fwd, r = body_axes(body)
    rel = v - head
    face = (parts == C["Face_Neck"]) & (rel @ fwd > 0.3 * r) & (np.abs(rel[:, 1]) < 0.5 * r)
    col = np.tile(np.array(BLACK, np.uint8), (len(v), 1))
    col[face] = SKIN
    off = np.full(len(v), 0.001)
    off[(parts == C["Face_Neck"]) & ~face & (v[:, 1] > head[1] - 0.5 * r)] = 0.004  # hair
    scan_v = v + n * off[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    return scan_v, f, fcol, body, parts


def test_skin_colour_comes_from_the_face_front_when_hair_and_gloves_cover_the_rest():
    scan_v, f, fcol, body, parts = _covered()
    lab = _lab(fcol)
    centre = scan_v[f].mean(1)
    offset, part = body_under(centre, body, GarmentParams())
    # the older estimate, the median of the hands and face lying on the body, is black here
    tol = GarmentParams().skin_offset
    sure = np.isin(part, [C["Left_Hand"], C["Right_Hand"], C["Face_Neck"]]) & (np.abs(offset) < tol)
    assert np.linalg.norm(np.median(lab[sure], axis=0) - _lab1(BLACK)) < 5
    got = skin_colour(lab, offset, part, centre, body, tol)
    assert np.linalg.norm(got - _lab1(SKIN)) < 3


def test_black_tight_trousers_are_trousers_when_only_the_face_is_bare():
    scan_v, f, fcol, body, parts = _covered()
    got = garment_prior(scan_v, f, fcol, body)
    fp = _face_mode(parts, f)
    legs = np.isin(fp, [C["Left_Upper_Leg"], C["Right_Upper_Leg"], C["Left_Lower_Leg"], C["Right_Lower_Leg"]])
    torso = fp == C["Torso"]
    assert (got[legs] == C["Lower_Clothing"]).mean() > 0.9
    assert (got[torso] == C["Upper_Clothing"]).mean() > 0.9


def _long_hair(hair_rgb, shirt_rgb, with_hair=False, length=0.05):
    """The template body in a shirt (offset 1 cm) and hair over the scalp that falls down the
    back to the shoulder blades (2 cm off the body). Returns the scan, the body, per-face: the
    back hair and the shirt's front (and, ``with_hair``, all the hair's faces)."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    head, fwd, r = body_axes(body)
    neck_y, chest_y = body.joints["neck"][1], body.joints["chest"][1]
    shirt = np.isin(parts, [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    scalp = (parts == C["Face_Neck"]) & (v[:, 1] > head[1]) & ((v - head) @ fwd < 0.3 * r)
    back = (v - head) @ fwd < -0.2 * r
    hang = shirt & back & (v[:, 1] > chest_y - length) & (np.abs(v[:, 0] - head[0]) < 2.0 * r)
    nape = (parts == C["Face_Neck"]) & back & (v[:, 1] <= head[1])
    col = np.tile(np.array(SKIN, np.uint8), (len(v), 1))
    off = np.zeros(len(v))
    col[shirt], off[shirt] = shirt_rgb, 0.01
    hair = scalp | hang | nape
    col[hair], off[hair] = hair_rgb, 0.02
    scan_v = v + n * off[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    inner = lambda m: m[f].all(1)  # noqa: E731  all three corners inside
    front = inner(shirt) & ((v[f].mean(1) - head) @ fwd > 0) & (v[f].mean(1)[:, 1] < neck_y - 0.05)
    out = scan_v, f, fcol, body, inner(hang) & (v[f].mean(1)[:, 1] < neck_y - 0.03), front
    return out + (inner(hair),) if with_hair else out


def test_long_hair_down_the_back_is_hair():
    scan_v, f, fcol, body, hang, front = _long_hair((150, 110, 70), (30, 60, 200))  # light brown, blue
    assert hang.sum() > 50
    got = garment_prior(scan_v, f, fcol, body)
    assert (got[hang] == C["Hair"]).mean() > 0.9
    assert (got[front] == C["Upper_Clothing"]).mean() > 0.95  # the shirt stays a shirt
    off = garment_prior(scan_v, f, fcol, body, params=GarmentParams(long_hair=False))
    assert (off[hang] == C["Hair"]).mean() < 0.5  # without the rule the torso part names it


def test_hair_of_the_shirts_colour_does_not_grow():
    scan_v, f, fcol, body, hang, front = _long_hair(BLACK, BLACK)
    got = garment_prior(scan_v, f, fcol, body)
    assert (got[front] == C["Upper_Clothing"]).mean() > 0.95
    assert (got[hang] == C["Hair"]).mean() < 0.5


def test_a_white_shirt_inside_a_fat_fit_is_a_shirt():
    # the fit is 12 mm fatter than the shirt (negative offsets: -2 units of skin evidence, the
    # floor); the colour alone (3.2 units of Lab distance from the skin) would not beat
    # it, but skin always has some red and yellow
    shirt_rgb = (236, 236, 236)
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    shirt = np.isin(parts, [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    col = np.tile(np.array(SKIN, np.uint8), (len(v), 1))
    col[shirt] = shirt_rgb
    scan_v = v + n * np.where(shirt, -0.012, 0.0)[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    inner = shirt[f].all(1)
    got = garment_prior(scan_v, f, fcol, body)
    assert (got[inner] == C["Upper_Clothing"]).mean() > 0.9
    plain = garment_prior(scan_v, f, fcol, body, params=GarmentParams(grey_weight=0.0))
    assert (plain[inner] == C["Upper_Clothing"]).mean() < 0.5


def test_a_hair_mesh_of_its_own_is_hair_even_in_the_shirts_colour():
    # as above, black hair on a black shirt, but the hair a separate shell 1 cm farther out (an
    # avatar's hair mesh: new vertices, no edge to the body): where it has its scalp's colour
    # it is hair
    # (hair to the waist: most of the shell lies over the torso, so the piece is not mostly
    # Hair, which regions.decide_pieces would settle alone)
    scan_v, f, fcol, body, hang, front, hair_faces = _long_hair(BLACK, BLACK, with_hair=True, length=0.3)
    n = _vertex_normals(scan_v, f)
    sf = f[hair_faces]
    used = np.unique(sf)
    remap = np.full(len(scan_v), -1)
    remap[used] = len(scan_v) + np.arange(len(used))
    all_v = np.concatenate([scan_v, scan_v[used] + n[used] * 0.01])
    all_f = np.concatenate([f, remap[sf]])
    all_col = np.concatenate([fcol, np.tile(np.array(BLACK, np.uint8), (len(sf), 1))])
    got = garment_prior(all_v, all_f, all_col, body)
    shell_hang = np.r_[np.zeros(len(f), bool), hang[hair_faces]]
    assert shell_hang.sum() > 50 and (got[shell_hang] == C["Hair"]).mean() > 0.9
    assert (got[:len(f)][front] == C["Upper_Clothing"]).mean() > 0.95  # the shirt stays a shirt


def test_a_ponytail_left_undecided_grows_from_the_scalp():
    """long_hair on a hand-made chain of triangles: 40 of scalp Hair behind the head, then 40
    the prior left undecided (255: far off the body) hanging down the back in the hair's colour,
    then 40 undecided of a blue bag: the ponytail becomes Hair, the bag stays undecided."""
    from hcdata.body.hair import long_hair

    body, _ = _template_body()
    head, fwd, r = body_axes(body)
    chest_y = body.joints["chest"][1]
    n = 40
    scalp = head + np.stack([np.zeros(n), np.linspace(0.2, 0.9, n) * r, -0.8 * r * np.ones(n)], 1)
    tail = head + np.stack([np.zeros(n), np.linspace(0.0, chest_y - head[1], n), -2.0 * r * np.ones(n)], 1)
    bag = tail[-1] + np.stack([np.zeros(n), np.linspace(-0.01, -0.2, n), np.zeros(n)], 1)
    centre = np.concatenate([scalp, tail, bag])
    labels = np.r_[np.full(n, C["Hair"]), np.full(2 * n, 255)].astype(np.uint8)
    lab = np.concatenate([np.tile(_lab1((90, 60, 40)), (2 * n, 1)), np.tile(_lab1((40, 60, 200)), (n, 1))])
    pairs = np.stack([np.arange(3 * n - 1), np.arange(1, 3 * n)], 1)
    got = long_hair(labels, centre, lab, pairs, body)
    assert (got[n:2 * n] == C["Hair"]).all()
    assert (got[2 * n:] == 255).all()
    assert (got[:n] == C["Hair"]).all()


def test_a_black_cap_on_brown_hair_is_apparel_a_two_tone_colour_step_is_not():
    from test_prelabel_regions import _sphere_head

    from hcdata.body.head import head_and_hands

    v, f, body, c = _sphere_head(40, 56)
    skin = np.array(SKIN)
    hair_rgb = np.array([120, 80, 50])
    back = (c[:, 2] < 0.1) | (c[:, 1] > 0.6)
    crown = c[:, 1] > 0.55
    for cap_rgb, want in (((25, 25, 25), C["Apparel"]), ((100, 66, 42), C["Hair"])):
        rgb = np.tile(skin, (len(f), 1))
        labels = np.full(len(f), C["Face_Neck"], np.uint8)
        offset = np.zeros(len(f))
        labels[back], rgb[back], offset[back] = C["Hair"], hair_rgb, 0.01
        rgb[crown] = cap_rgb
        lab = _lab(rgb.astype(np.uint8))
        out = head_and_hands(labels, v, f, lab, offset, np.full(len(f), C["Face_Neck"], np.uint8),
                             _lab1(SKIN), body, GarmentParams())
        assert (out[crown] == want).mean() > 0.95, cap_rgb
        assert (out[back & ~crown & (c[:, 1] < 0.3)] == C["Hair"]).all()


def test_dark_strands_in_long_hair_are_filled_in():
    # light brown hair over a dark brown top, a fifth of the hanging hair's triangles a dark
    # strand the colour of the top: growth skips them (too close to the top's colour); the
    # filling then takes every one with two or more grown edge neighbours
    from dataclasses import replace as _replace

    from hcdata.body import hair as hair_mod
    from hcdata.body.regions import triangle_edges

    scan_v, f, fcol, body, hang, front = _long_hair((150, 110, 70), (40, 28, 20))
    rng = np.random.default_rng(0)
    strand = hang & (rng.random(len(f)) < 0.2)
    fcol = fcol.copy()
    fcol[strand] = (44, 31, 22)
    assert strand.sum() > 20
    base = hair_mod.HairParams()
    orig = hair_mod.HairParams
    try:
        hair_mod.HairParams = lambda: _replace(base, fill_iters=0)  # noqa: E731
        unfilled = garment_prior(scan_v, f, fcol, body)
    finally:
        hair_mod.HairParams = orig
    assert (unfilled[strand] == C["Hair"]).mean() < 0.2
    got = garment_prior(scan_v, f, fcol, body)
    # the first round, counted on the mesh from what grew
    pairs, _ = triangle_edges(f, scan_v)
    grown = (unfilled == C["Hair"]).astype(int)
    n = np.bincount(pairs[:, 0], weights=grown[pairs[:, 1]], minlength=len(f)) + \
        np.bincount(pairs[:, 1], weights=grown[pairs[:, 0]], minlength=len(f))
    first = strand & (n >= 2)
    assert first.sum() > 0.5 * strand.sum()
    assert (got[first] == C["Hair"]).all()
    assert (got[strand] == C["Hair"]).mean() > 0.75
    assert (got[front] == C["Upper_Clothing"]).mean() > 0.95
