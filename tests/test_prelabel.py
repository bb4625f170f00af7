"""Garment-aware prior (hcdata/body/garment.py): known constructions, a score against the
synthetic humans' ground truth, and proof that it does not read that ground truth."""
from __future__ import annotations

import shutil

import numpy as np

from hcdata.body import body_from_vertices
from hcdata.body.garment import garment_prior
from hcdata.classes import CLASS_ID as C, IGNORE, NUM_CLASSES, body_prior_labels
from hcdata.renders import list_scans, load_scan

from conftest import small_rig


def _template_body():
    from hcdata.synth.humans import load_template, lower_arms, template_parts

    t = load_template("smpl_male")
    parts = template_parts("smpl")
    v = lower_arms(t["vertices"].astype(np.float64), parts, 45.0)
    v = (v - v.mean(0)) / (np.ptp(v, 0).max() / 2)  # normalized units, like render time
    return body_from_vertices(v, t["faces"], "mesh"), parts


def _vertex_normals(v, f):
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _face_mode(vl, f):
    return np.where(vl[f[:, 0]] == vl[f[:, 1]], vl[f[:, 0]], vl[f[:, 2]])


def test_constructed_shirt_trousers_hair_and_skin_top():
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    skin = np.array([200, 150, 120], np.uint8)
    col = np.tile(skin, (len(v), 1))
    off = np.zeros(len(v))
    shirt = np.isin(parts, [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    legs = np.isin(parts, [C["Left_Upper_Leg"], C["Right_Upper_Leg"]])
    off[shirt], col[shirt] = 0.012, (30, 60, 200)
    off[legs], col[legs] = 0.015, (40, 40, 40)
    head = parts == C["Face_Neck"]
    hair = head & (v[:, 1] > v[head, 1].max() - 0.08)
    off[hair], col[hair] = 0.02, (60, 40, 20)
    scan_v = v + n * off[:, None]
    fcol = np.round(col[f].astype(float).mean(1)).astype(np.uint8)
    got = garment_prior(scan_v, f, fcol, body)
    # faces well inside each region (all three corners in it) get the worn / skin class
    want = np.select([_face_mode(shirt, f), _face_mode(legs, f), _face_mode(hair, f)],
                     [C["Upper_Clothing"], C["Lower_Clothing"], C["Hair"]], _face_mode(parts, f).astype(int))
    inner = np.ones(len(f), bool)
    for region in (shirt, legs, hair):
        k = region[f].sum(1)
        inner &= (k == 0) | (k == 3)
    assert (got[inner] == want[inner]).mean() > 0.97
    for cls in ("Upper_Clothing", "Lower_Clothing", "Hair"):
        sel = inner & (want == C[cls])
        assert sel.sum() > 50 and (got[sel] == C[cls]).mean() > 0.95, cls
    hands = inner & np.isin(_face_mode(parts, f), [C["Left_Hand"], C["Right_Hand"]])
    assert (got[hands] == _face_mode(parts, f)[hands]).mean() > 0.97  # bare skin keeps its part
    # A skin-coloured top lying on the body is invisible to the prior (documented limitation).
    tight = v + n * (np.where(shirt, 0.002, 0.0))[:, None]
    got = garment_prior(tight, f, np.tile(skin, (len(f), 1)), body)
    assert (got[_face_mode(shirt, f) & inner] == C["Upper_Clothing"]).mean() < 0.05


def test_loose_fit_does_not_dress_bare_skin():
    """A body fit off by a smooth ~8 mm field: bare arms, hands and legs stay skin, the shirt
    stays a shirt (the offset unit follows the noise measured on the hands)."""
    body, parts = _template_body()
    v, f = body.vertices, body.faces
    n = _vertex_normals(v, f)
    shirt = np.isin(parts, [C["Torso"], C["Left_Upper_Arm"], C["Right_Upper_Arm"]])
    col = np.where(shirt[:, None], np.array([[150, 110, 90]]), np.array([[200, 150, 120]])).astype(np.uint8)
    scan_v = v + n * np.where(shirt, 0.014, 0.0)[:, None]
    rng = np.random.default_rng(3)
    field = rng.standard_normal(len(v))
    for _ in range(8):  # smooth over the mesh: a fit error is low-frequency
        acc, cnt = np.zeros(len(v)), np.zeros(len(v))
        for a in range(3):
            for b in range(3):
                np.add.at(acc, f[:, a], field[f[:, b]])
                np.add.at(cnt, f[:, a], 1)
        field = acc / cnt
    field *= 0.009 / field.std()
    loose = body_from_vertices(v + n * field[:, None], f, "mesh")
    got = garment_prior(scan_v, f, np.round(col[f].mean(1)).astype(np.uint8), loose)
    pf = _face_mode(parts, f)
    bare = np.isin(pf, [C[n] for n in ("Left_Lower_Arm", "Right_Lower_Arm", "Left_Hand", "Right_Hand",
                                       "Left_Upper_Leg", "Right_Upper_Leg", "Left_Lower_Leg", "Right_Lower_Leg")])
    bare &= shirt[f].sum(1) == 0
    assert (got[bare] == pf[bare]).mean() > 0.95  # 0.87 when offsets are not scaled by the noise
    inner_shirt = shirt[f].all(1)
    assert (got[inner_shirt] == C["Upper_Clothing"]).mean() > 0.9


def _ious(pred, gt):
    keep = gt != IGNORE
    p, g = np.where(pred[keep] < NUM_CLASSES, pred[keep], NUM_CLASSES), gt[keep]
    ious = {}
    for c in range(NUM_CLASSES):
        inter, union = ((p == c) & (g == c)).sum(), ((p == c) | (g == c)).sum()
        if union:
            ious[c] = inter / union
    return ious


def test_prior_pass_beats_body_prior_on_seed0(rendered):
    """Seed 0 (the tests' seed; docs report other seeds via bench/bench_prelabel.py)."""
    for d in list_scans(rendered):
        scan = load_scan(d)
        body, garment = [], []
        for v in ("full_000", "full_003", "full_006", "full_009", "upper_000", "face_006"):
            gt, alpha, parts = scan.read(v, "gt_labels"), scan.read(v, "alpha") > 0, scan.read(v, "parts")
            body.append((body_prior_labels(alpha, parts), gt))
            garment.append((body_prior_labels(alpha, parts, scan.read(v, "prior")), gt))
        cat = lambda xs: (np.concatenate([a.ravel() for a, _ in xs]), np.concatenate([b.ravel() for _, b in xs]))  # noqa: E731
        ib, ig = _ious(*cat(body)), _ious(*cat(garment))
        mb, mg = np.mean(list(ib.values())), np.mean(list(ig.values()))
        assert mg >= 0.6 and mg > mb + 0.3, (d.name, mb, mg)
        for cls in ("Upper_Clothing", "Lower_Clothing", "Hair"):
            assert ig.get(C[cls], 0.0) > 0.7, (d.name, cls, ig.get(C[cls]))


def test_prior_never_reads_ground_truth(sample_scans, tmp_path):
    from hcdata.render import RenderOptions, render_all
    from hcdata.scans import discover_scans

    src = sample_scans / "synth_000_001"
    for name, keep_gt in (("with", True), ("without", False)):
        d = tmp_path / name / "scans" / "s"
        shutil.copytree(src, d)
        if not keep_gt:
            (d / "gt_parts.npy").unlink()
        render_all(discover_scans(d.parent), tmp_path / name / "out", RenderOptions(rig=small_rig(48)))
    a, b = load_scan(tmp_path / "with" / "out" / "s"), load_scan(tmp_path / "without" / "out" / "s")
    assert "gt_labels" in a.passes and "gt_labels" not in b.passes
    for v in a.view_names:
        assert np.array_equal(a.read(v, "prior"), b.read(v, "prior"))
