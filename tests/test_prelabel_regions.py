"""The colour-region prior: exact graph cuts, boundaries on colour edges, the head rules."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from hcdata.body import Body
from hcdata.body.garment import GarmentParams, garment_prior
from hcdata.body.graphcut import FORBID, alpha_expansion, energy, expand
from hcdata.body.head import hair_gamut, head_and_hands
from hcdata.body.regions import triangle_edges
from hcdata.classes import CLASS_ID as C

from test_prelabel import _face_mode, _template_body, _vertex_normals


# ----------------------------------------------------------------------------- graph cut

def _brute(unary, edges, weights, allowed=None):
    n, k = unary.shape
    best = None
    for x in itertools.product(range(k), repeat=n):
        x = np.array(x)
        if allowed is not None and not allowed(x):
            continue
        if unary[np.arange(n), x].max() >= FORBID:
            continue
        e = energy(x, unary, edges, weights)
        best = e if best is None else min(best, e)
    return best


def test_energy_by_hand():
    u = np.array([[0, 5], [4, 1], [3, 3]])
    e = np.array([[0, 1], [1, 2]])
    w = np.array([2, 7])
    # labels (0, 1, 1): unary 0 + 1 + 3, edge 0-1 cut (2), edge 1-2 not: 6
    assert energy(np.array([0, 1, 1]), u, e, w) == 6
    assert energy(np.array([1, 1, 1]), u, e, w) == 9


def test_two_labels_is_the_exact_minimum():
    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(2, 9))
        u = rng.integers(0, 30, (n, 2))
        pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.5]).reshape(-1, 2)
        w = rng.integers(0, 25, len(pairs))
        got = alpha_expansion(u, pairs, w)
        assert energy(got, u, pairs, w) == _brute(u, pairs, w)


def test_each_expansion_move_is_exact_and_forbidden_labels_are_never_taken():
    rng = np.random.default_rng(1)
    for _ in range(60):
        n, k = int(rng.integers(2, 7)), int(rng.integers(3, 5))
        u = rng.integers(0, 20, (n, k))
        u[rng.integers(0, n), rng.integers(1, k)] = FORBID
        pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.6]).reshape(-1, 2)
        w = rng.integers(0, 15, len(pairs))
        u[:, 0] = np.minimum(u[:, 0], FORBID - 1)  # label 0 allowed everywhere
        init = rng.integers(0, k, n)  # a mixed start: moves meet pairs of two other labels
        init[u[np.arange(n), init] >= FORBID] = 0
        for a in range(k):
            got = expand(init, a, u, pairs, w)
            assert u[np.arange(n), got].max() < FORBID
            want = _brute(u, pairs, w, allowed=lambda x: np.all((x == init) | (x == a)))
            assert energy(got, u, pairs, w) == want
        lab = alpha_expansion(u, pairs, w, init=init)
        assert energy(lab, u, pairs, w) <= 2 * _brute(u, pairs, w)  # the Potts bound


def test_chain_cuts_at_the_weak_edge():
    # 6 nodes in a row, the first wants A, the last wants B, the middle ones do not care; edges
    # are strong except between nodes 3 and 4: the boundary must fall there.
    u = np.zeros((6, 2), np.int64)
    u[0] = (0, 100)
    u[5] = (100, 0)
    pairs = np.array([[i, i + 1] for i in range(5)])
    w = np.array([50, 50, 50, 1, 50])
    assert alpha_expansion(u, pairs, w).tolist() == [0, 0, 0, 0, 1, 1]


def test_triangle_edges_of_two_quads():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    pairs, length = triangle_edges(f, v)
    got = sorted(tuple(sorted(p)) for p in pairs.tolist())
    assert got == [(0, 1), (0, 3), (2, 3)]
    assert sorted(np.round(length, 6).tolist()) == [1.0, round(np.sqrt(2), 6), round(np.sqrt(2), 6)]


# ----------------------------------------------------------------------------- hem on colour

def _dressed(hem_shift: float):
    """The template body dressed in a shirt and trousers whose hem lies ``hem_shift`` above the
    body's own Torso / Upper_Leg seam (negative: a long top). Returns (scan vertices, faces,
    face colours, body, per-face: worn, above-hem)."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    torso, thigh = parts == C["Torso"], np.isin(parts, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]])
    seam = np.median(np.concatenate([v[torso, 1][v[torso, 1] < np.percentile(v[torso, 1], 10)],
                                     v[thigh, 1][v[thigh, 1] > np.percentile(v[thigh, 1], 90)]]))
    worn = torso | thigh | np.isin(parts, [C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    scan_v = v + n * np.where(worn, 0.012, 0.0)[:, None]
    cf = v[f].mean(1)
    above = cf[:, 1] > seam + hem_shift
    wf = worn[f].all(1)
    col = np.tile(np.array([200, 150, 120], np.uint8), (len(f), 1))
    col[wf & above] = (40, 90, 200)  # blue shirt
    col[wf & ~above] = (60, 50, 40)  # brown trousers
    upper_part = np.isin(_face_mode(parts, f), [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    return scan_v, f, col, body, wf, above, cf, seam, upper_part


@pytest.mark.parametrize("shift", [0.05, -0.05])
def test_waist_boundary_follows_the_hem_not_the_body_seam(shift):
    scan_v, f, col, body, wf, above, cf, seam, upper_part = _dressed(shift)
    # the triangles between body seam and hem, 1 cm off the hem: the body part says one
    # garment, the colour the other
    want = np.where(above, C["Upper_Clothing"], C["Lower_Clothing"])
    band = wf & (upper_part != above) & (np.abs(cf[:, 1] - (seam + shift)) > 0.01) & (np.abs(cf[:, 0]) < 0.15)
    assert band.sum() > 40
    got = garment_prior(scan_v, f, col, body)
    assert (got[band] == want[band]).mean() > 0.9
    torso_worn = wf & (np.abs(cf[:, 1] - (seam + shift)) > 0.02) & (np.abs(cf[:, 0]) < 0.15) & (cf[:, 1] > seam - 0.25)
    assert (got[torso_worn] == want[torso_worn]).mean() > 0.95
    # without the colour cut the body seam decides: the band is mostly the other garment
    plain = garment_prior(scan_v, f, col, body, params=GarmentParams(follow_colour=False, head_rules=False))
    assert (plain[band] == want[band]).mean() < 0.3


def test_prior_is_deterministic():
    scan_v, f, col, body, *_ = _dressed(0.05)
    a = garment_prior(scan_v, f, col, body)
    b = garment_prior(scan_v.copy(), f.copy(), col.copy(), body)
    assert a.dtype == np.uint8 and a.shape == (len(f),)
    assert np.array_equal(a, b)


# ----------------------------------------------------------------------------- the head

def _uv_sphere(n_lat=28, n_lon=40):
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    v = [[0, 1, 0]]
    for t in lat[1:-1]:
        for p in lon:
            v.append([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)])
    v.append([0, -1, 0])
    v = np.array(v)
    f = []
    for j in range(n_lon):
        f.append([0, 1 + j, 1 + (j + 1) % n_lon])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            f += [[a, c, d], [a, d, b]]
    last = len(v) - 1
    base = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        f.append([base + j, last, base + (j + 1) % n_lon])
    return v, np.array(f)


def _sphere_head(n_lat=28, n_lon=40, r=0.1):
    """A head for the head rules: a sphere of radius ``r`` facing +z, its body 2 % smaller
    (all Face_Neck), the head joint at its centre. Returns (vertices, faces, body, unit
    directions of the face centres)."""
    v, f = _uv_sphere(n_lat, n_lon)
    v = v * r
    body = Body(kind="mesh", vertices=v * 0.98, faces=f, parts=np.full(len(v), C["Face_Neck"], np.uint8),
                joints={"head": np.zeros(3), "neck": np.array([0, -1.5 * r, 0]), "pelvis": np.array([0, -8 * r, 0]),
                        "chest": np.array([0, -4 * r, 0])})
    return v, f, body, v[f].mean(1) / r


def test_head_rules_on_a_constructed_head():
    """A head (unit sphere, facing +z, head joint at its centre): hair on the back and top, a
    red cap patch on the crown, eyebrows (dark, on the skin) and glasses (blue, off the skin) in
    the face, a painted dark goatee on the skin."""
    from hcdata.body.garment import _lab

    v, f, body, c = _sphere_head()
    skin = np.array([205, 160, 130])
    hair_rgb = np.array([50, 35, 25])
    rgb = np.tile(skin, (len(f), 1))
    labels = np.full(len(f), C["Face_Neck"], np.uint8)
    offset = np.zeros(len(f))
    back = (c[:, 2] < 0.3) | (c[:, 1] > 0.6)
    labels[back], rgb[back], offset[back] = C["Hair"], hair_rgb, 0.01
    cap = c[:, 1] > 0.85
    rgb[cap] = (200, 30, 30)
    brows = (c[:, 2] > 0.8) & (np.abs(c[:, 1] - 0.3) < 0.06) & (np.abs(c[:, 0]) > 0.15) & (np.abs(c[:, 0]) < 0.4)
    labels[brows], rgb[brows], offset[brows] = C["Hair"], hair_rgb, 0.0
    glasses = (c[:, 2] > 0.7) & (np.abs(c[:, 1] - 0.12) < 0.1)
    labels[glasses], rgb[glasses], offset[glasses] = C["Hair"], (40, 80, 210), 0.02
    beard = (c[:, 2] > 0.5) & (c[:, 1] < -0.5) & (np.abs(c[:, 0]) < 0.35)  # a goatee
    labels[beard], rgb[beard], offset[beard] = C["Hair"], hair_rgb, 0.0
    hairline = (c[:, 2] > 0.5) & (c[:, 1] > 0.45) & (c[:, 1] < 0.56) & ~back  # a soft hairline:
    labels[hairline], offset[hairline] = C["Hair"], 0.01  # hair and skin blended, off the skin
    rgb[hairline] = (hair_rgb + skin) // 2
    lab = _lab(rgb.astype(np.uint8))
    gp = GarmentParams()
    out = head_and_hands(labels, v, f, lab, offset, np.full(len(f), C["Face_Neck"], np.uint8),
                         _lab(skin[None].astype(np.uint8))[0], body, gp)
    assert (out[brows] == C["Face_Neck"]).all()  # dark features on the skin are face
    assert (out[beard] == C["Face_Neck"]).all()  # a painted beard lies on the skin
    assert (out[glasses] == C["Apparel"]).mean() > 0.95
    assert (out[cap & back] == C["Apparel"]).mean() > 0.95
    assert hairline.sum() > 10 and not (out[hairline] == C["Apparel"]).any()  # not glasses
    nape = back & ~cap & (c[:, 1] < 0.5)
    assert (out[nape] == C["Hair"]).all()


def test_black_glasses_near_the_face_and_a_painted_jaw_beard():
    """A unit-sphere head (as above) with dark hair on the back and top; black glasses at eye
    level lying 3 mm off the face (within the on-skin tolerance: a loose fit cannot tell), red
    lips and a hair-coloured beard painted on the skin along the jaw, outside the face zone."""
    from hcdata.body.garment import _lab

    v, f, body, c = _sphere_head(40, 56)
    skin, hair_rgb = np.array([205, 160, 130]), np.array([45, 38, 36])
    rgb = np.tile(skin, (len(f), 1))
    labels = np.full(len(f), C["Face_Neck"], np.uint8)
    offset = np.zeros(len(f))
    back = (c[:, 2] < 0.0) | (c[:, 1] > 0.75)
    labels[back], rgb[back], offset[back] = C["Hair"], hair_rgb, 0.01
    # the frame: a band across both eyes at eye level (y 0.1..0.3 of the way to the top)
    glasses = (c[:, 2] > 0.45) & (np.abs(c[:, 1] - 0.2) < 0.08) & ~back
    labels[glasses], rgb[glasses], offset[glasses] = C["Hair"], (6, 6, 6), 0.003
    lips = (c[:, 2] > 0.85) & (np.abs(c[:, 1] + 0.45) < 0.05) & (np.abs(c[:, 0]) < 0.25)
    labels[lips], rgb[lips], offset[lips] = C["Hair"], (170, 40, 50), 0.0
    jaw = (c[:, 1] < -0.55) & (c[:, 2] > -0.3) & (c[:, 2] < 0.6) & (np.abs(c[:, 0]) > 0.5)
    labels[jaw], rgb[jaw], offset[jaw] = C["Hair"], hair_rgb, 0.0
    lab = _lab(rgb.astype(np.uint8))
    out = head_and_hands(labels, v, f, lab, offset, np.full(len(f), C["Face_Neck"], np.uint8),
                         _lab(skin[None].astype(np.uint8))[0], body, GarmentParams())
    assert glasses.sum() > 50 and (out[glasses] == C["Apparel"]).mean() > 0.95
    assert lips.sum() > 5 and (out[lips] == C["Face_Neck"]).all()  # lips on the skin: face
    assert jaw.sum() > 20 and (out[jaw] == C["Face_Neck"]).mean() > 0.95
    assert (out[back & ~jaw & (c[:, 1] < 0.5)] == C["Hair"]).all()
    # the same beard standing 2 cm off the skin is a beard: Hair
    offset[jaw] = 0.02
    out = head_and_hands(labels, v, f, lab, offset, np.full(len(f), C["Face_Neck"], np.uint8),
                         _lab(skin[None].astype(np.uint8))[0], body, GarmentParams())
    assert (out[jaw] == C["Hair"]).mean() > 0.95


def test_hair_gamut():
    from hcdata.body.garment import _lab

    for rgb, want in [((50, 35, 25), True), ((230, 200, 140), True), ((20, 20, 20), True),
                      ((40, 80, 210), False), ((30, 160, 60), False), ((200, 30, 30), False),
                      ((60, 110, 110), False), ((70, 90, 140), False)]:  # muted teal, denim blue
        assert hair_gamut(_lab(np.array([rgb], np.uint8))[0]) == want, rgb


def test_a_hand_is_apparel_only_when_it_looks_like_a_glove():
    v, f = _uv_sphere(10, 12)
    body = Body(kind="mesh", vertices=v, faces=f, parts=np.full(len(v), C["Left_Hand"], np.uint8),
                joints={"head": np.array([0, 10.0, 0]), "neck": np.array([0, 9.0, 0])})
    part = np.full(len(f), C["Left_Hand"], np.uint8)
    from hcdata.body.garment import _lab

    skin = _lab(np.array([[205, 160, 130]], np.uint8))[0]
    c = v[f].mean(1)
    tips = c[:, 1] > 0.7  # a few dark fingertips: not a glove
    labels = np.where(tips, C["Apparel"], C["Left_Hand"]).astype(np.uint8)
    lab = np.tile(skin, (len(f), 1))
    lab[tips] = _lab(np.array([[40, 30, 30]], np.uint8))[0]
    out = head_and_hands(labels, v, f, lab, np.zeros(len(f)), part, skin, body, GarmentParams())
    assert (out == C["Left_Hand"]).all()
    glove = c[:, 1] > -0.6  # most of the hand, black leather
    labels = np.where(glove, C["Apparel"], C["Left_Hand"]).astype(np.uint8)
    lab = np.tile(skin, (len(f), 1))
    lab[glove] = _lab(np.array([[25, 25, 25]], np.uint8))[0]
    out = head_and_hands(labels, v, f, lab, np.zeros(len(f)), part, skin, body, GarmentParams())
    assert (out[glove] == C["Apparel"]).all()
    # skin-coloured "Apparel" (a hand in a pocket read as worn by its offset) goes back
    lab = np.tile(skin, (len(f), 1))
    out = head_and_hands(labels, v, f, lab, np.zeros(len(f)), part, skin, body, GarmentParams())
    assert (out == C["Left_Hand"]).all()


def test_undecided_triangles_join_their_colour_region():
    from hcdata.body.regions import fill_far

    region = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    labels = np.array([3, 3, 3, 255, 22, 255, 255, 255], np.uint8)  # hair + ponytail, coat + hem, a bag
    area = np.ones(8)
    out = fill_far(labels, region, area, 0.7)
    assert out.tolist() == [3, 3, 3, 3, 22, 22, 255, 255]
    mixed = np.array([3, 22, 3, 255, 22, 255, 255, 255], np.uint8)  # no class holds 70 % of region 0
    assert fill_far(mixed, region, area, 0.7)[3] == 255


def test_one_side_per_shoe_from_the_body_side():
    from hcdata.body.regions import shoe_sides

    # two shoes of two triangles each (a strip of four triangles, the middle edge cut): the left
    # one at +x, the right at -x; the part table gave each a mixed side
    centre = np.array([[0.3, 0, 0], [-0.05, 0, 0], [-0.3, 0, 0], [-0.35, 0, 0], [0.0, 1, 0]])  # a toe over the middle
    pairs = np.array([[0, 1], [2, 3], [1, 4]])
    labels = np.array([C["Right_Shoe"], C["Left_Shoe"], C["Left_Shoe"], C["Right_Shoe"], C["Torso"]], np.uint8)
    out = shoe_sides(labels, centre, pairs, np.zeros(3), np.array([1.0, 0, 0]))
    assert out.tolist() == [C["Left_Shoe"]] * 2 + [C["Right_Shoe"]] * 2 + [C["Torso"]]
    # a body facing the other way (its left at -x): the sides follow the body, not the world
    out = shoe_sides(labels, centre, pairs, np.zeros(3), np.array([-1.0, 0, 0]))
    assert out.tolist() == [C["Right_Shoe"]] * 2 + [C["Left_Shoe"]] * 2 + [C["Torso"]]


def test_coarse_graph_keeps_the_energy_of_cell_constant_labellings():
    from hcdata.body.regions import _coarsen

    rng = np.random.default_rng(5)
    n, k = 200, 3
    centre = rng.random((n, 3))
    area = rng.random(n) + 0.1
    k_of = rng.integers(0, k, n)
    ua = rng.random((n, k)) * 10
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))])
    w = rng.random(len(pairs)) * 5
    node, un, pn, wn = _coarsen(centre, area, k_of, ua, pairs, w, 30)
    assert node.max() + 1 < n  # it did coarsen
    for _ in range(5):
        lab_c = rng.integers(0, k, node.max() + 1)
        lab = lab_c[node]
        fine = ua[np.arange(n), lab].sum() + w[lab[pairs[:, 0]] != lab[pairs[:, 1]]].sum()
        coarse = un[np.arange(len(un)), lab_c].sum() + wn[lab_c[pn[:, 0]] != lab_c[pn[:, 1]]].sum()
        assert np.isclose(fine, coarse)
    # every cell holds one prior class
    assert all(len(np.unique(k_of[node == c])) == 1 for c in range(node.max() + 1))
