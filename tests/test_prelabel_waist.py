"""Belts go with the trousers (hcdata.body.waist), on the SMPL template dressed by hand."""
from __future__ import annotations

import numpy as np
import pytest

from hcdata.body.garment import GarmentParams, garment_prior
from hcdata.classes import CLASS_ID as C

from test_prelabel import _template_body, _vertex_normals

SKIN = (205, 160, 130)


def _belted(belt_rgb, collar_rgb=None):
    """Template body: a white shirt over torso and arms, grey trousers over the thighs, and a
    7 cm band of ``belt_rgb`` around the hips at the top of the trousers; ``collar_rgb``
    paints the shirt's neck and cuffs (a layer seen elsewhere). Returns the scan and per-face
    the band (all corners in it)."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    torso, thigh = parts == C["Torso"], np.isin(parts, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]])
    arms = np.isin(parts, [C["Left_Upper_Arm"], C["Right_Upper_Arm"], C["Left_Lower_Arm"], C["Right_Lower_Arm"]])
    waist = body.joints["pelvis"][1] + 0.04
    hips = torso | thigh
    band = hips & (np.abs(v[:, 1] - waist) < 0.035)
    col = np.tile(np.array(SKIN, np.uint8), (len(v), 1))
    off = np.zeros(len(v))
    shirt = (torso & (v[:, 1] > waist)) | arms
    trousers = hips & (v[:, 1] <= waist)
    col[shirt], off[shirt] = (240, 240, 240), 0.01
    col[trousers], off[trousers] = (110, 110, 115), 0.01
    col[band] = belt_rgb
    if collar_rgb is not None:
        chest = body.joints["chest"][1]
        col[torso & (v[:, 1] > chest + 0.12)] = collar_rgb
        col[arms & (np.abs(v[:, 0]) > np.percentile(np.abs(v[arms, 0]), 85))] = collar_rgb
    scan_v = v + n * off[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    return scan_v, f, fcol, body, band[f].all(1)


def test_a_brown_belt_between_shirt_and_trousers_is_lower_clothing():
    scan_v, f, fcol, body, band = _belted((90, 55, 30))
    assert band.sum() >= 40
    got = garment_prior(scan_v, f, fcol, body)
    assert (got[band] == C["Lower_Clothing"]).mean() > 0.9
    off = garment_prior(scan_v, f, fcol, body, params=GarmentParams(belts=False))
    assert (off[band] == C["Lower_Clothing"]).mean() < 0.5


@pytest.mark.parametrize("band_rgb, collar_rgb", [
    ((232, 232, 232), None),  # the shirt's own hem band
    ((40, 40, 140), (40, 40, 140)),  # a layer: blue at the waist, and at the neck and cuffs
])
def test_a_hem_band_or_a_layer_seen_elsewhere_stays_upper_clothing(band_rgb, collar_rgb):
    scan_v, f, fcol, body, band = _belted(band_rgb, collar_rgb)
    got = garment_prior(scan_v, f, fcol, body)
    assert (got[band] == C["Upper_Clothing"]).mean() > 0.9
