"""Boots grown from the foot up the shin (hcdata.body.feet), on the SMPL template dressed by hand."""
from __future__ import annotations

import numpy as np

from hcdata.body.garment import GarmentParams, garment_prior
from hcdata.classes import CLASS_ID as C

from test_prelabel import _face_mode, _template_body, _vertex_normals

SKIN = (205, 160, 130)
SHOES = (C["Left_Shoe"], C["Right_Shoe"])


def _booted(boot_rgb, trousers_rgb=(120, 120, 120)):
    """The template body (one piece) in trousers (8 mm off the legs) and boots whose shaft
    covers the lower 60 % of the shins. Returns the scan, per-face: the shaft (over the shins),
    the thighs."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    shin = np.isin(parts, [C["Left_Lower_Leg"], C["Right_Lower_Leg"]])
    foot = np.isin(parts, [C["Left_Foot"], C["Right_Foot"]])
    thigh = np.isin(parts, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]])
    top = v[shin, 1].min() + 0.6 * np.ptp(v[shin, 1])
    shaft = shin & (v[:, 1] < top)
    col = np.tile(np.array(SKIN, np.uint8), (len(v), 1))
    off = np.zeros(len(v))
    col[thigh | shin], off[thigh | shin] = trousers_rgb, 0.008
    col[shaft | foot], off[shaft | foot] = boot_rgb, 0.01
    scan_v = v + n * off[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    fp = _face_mode(parts, f)
    inner_shaft = shaft[f].all(1) & (v[f].mean(1)[:, 1] < top - 0.02)
    return scan_v, f, fcol, body, inner_shaft, thigh[f].all(1) & np.isin(fp, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]])


def test_a_boot_of_its_own_colour_grows_up_the_shin():
    scan_v, f, fcol, body, shaft, thigh = _booted((110, 25, 30))  # dark red boots, grey trousers
    assert shaft.sum() > 100
    got = garment_prior(scan_v, f, fcol, body)
    assert np.isin(got[shaft], SHOES).mean() > 0.9
    assert (got[thigh] == C["Lower_Clothing"]).mean() > 0.95
    off = garment_prior(scan_v, f, fcol, body, params=GarmentParams(boots=False))
    assert np.isin(off[shaft], SHOES).mean() < 0.5  # the per-triangle prior names it after the shin


def test_a_boot_of_the_trousers_colour_stays_trousers_on_one_piece():
    scan_v, f, fcol, body, shaft, thigh = _booted((120, 120, 120))
    got = garment_prior(scan_v, f, fcol, body)
    assert np.isin(got[shaft], SHOES).mean() < 0.5
    assert (got[thigh] == C["Lower_Clothing"]).mean() > 0.95


def test_a_boot_modelled_as_its_own_mesh_is_footwear_whatever_its_colour():
    # the same scan, the boots a separate shell (new vertices: no edge to the legs), black like
    # the trousers
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    shin = np.isin(parts, [C["Left_Lower_Leg"], C["Right_Lower_Leg"]])
    foot = np.isin(parts, [C["Left_Foot"], C["Right_Foot"]])
    top = v[shin, 1].min() + 0.6 * np.ptp(v[shin, 1])
    legs = np.isin(parts, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]]) | shin
    black = np.array([30, 30, 32], np.uint8)
    col = np.tile(np.array(SKIN, np.uint8), (len(v), 1))
    col[legs | foot] = black
    scan_v = v + n * np.where(legs | foot, 0.006, 0.0)[:, None]
    boot_f = f[((shin & (v[:, 1] < top)) | foot)[f].all(1)]
    used = np.unique(boot_f)
    remap = np.full(len(v), -1)
    remap[used] = len(v) + np.arange(len(used))
    all_v = np.concatenate([scan_v, v[used] + n[used] * 0.012])
    all_f = np.concatenate([f, remap[boot_f]])
    fcol = np.concatenate([np.round(col[f].astype(float).mean(1)), np.tile(black, (len(boot_f), 1))]).astype(np.uint8)
    got = garment_prior(all_v, all_f, fcol, body)
    boot = np.arange(len(all_f)) >= len(f)
    assert np.isin(got[boot], SHOES).mean() > 0.95
    off = garment_prior(all_v, all_f, fcol, body, params=GarmentParams(boots=False))
    assert np.isin(off[boot], SHOES).mean() < 0.8
