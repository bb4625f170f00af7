"""What a positive click may take (annotate/state/reach.py, "What it may take", issue 26) and
which views get a click as a point rather than its lifted mask (views/propagation.py,
LIFT_FINER): hand-made maps, and the toy scan with the tests' tiny SAM-shaped decoder (discs
around the points), checked against the toy's own parts pass and its cameras' pinhole maths."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from hcdata.classes import CLASS_ID, IGNORE  # noqa: E402

from annotate.state import edits, reach  # noqa: E402
from annotate.views import propagation  # noqa: E402

UC = CLASS_ID["Upper_Clothing"]


def test_spill_zone_by_hand():
    """Pre-labels: Torso on columns 0-9, Left_Hand on 10-19, unknown (255) on 20-29, of a
    10-row map. A click for Upper_Clothing at (row 5, col 4) on the torso with r = 1.5: the
    zone is the torso (the class under the point), the unknown columns, and no hand pixel
    (the nearest lies 5.5 px from the point); what the object held stays in."""
    pre = np.zeros((10, 30), np.uint8)
    pre[:, :10] = CLASS_ID["Torso"]
    pre[:, 10:20] = CLASS_ID["Left_Hand"]
    pre[:, 20:] = IGNORE
    z = reach.spill_zone(pre, UC, [(4.5, 5.5)], None, 1.5)
    expect = np.zeros_like(z)
    expect[:, :10] = expect[:, 20:] = True
    assert np.array_equal(z, expect)
    # a point 1 px from the hand columns (col 9): its disc of 1.5 takes column 10 at rows 4-6
    z = reach.spill_zone(pre, UC, [(9.5, 5.5)], None, 1.5)
    assert sorted(zip(*np.nonzero(z[:, 10:20]))) == [(4, 0), (5, 0), (6, 0)]
    held = np.zeros_like(z)
    held[0, 15] = True
    assert reach.spill_zone(pre, UC, [(4.5, 5.5)], held, 1.5)[0, 15]
    # a click on the hand itself: the hand is pointed at, so all of it may go to the class
    assert reach.spill_zone(pre, UC, [(14.5, 5.5)], None, 1.5)[:, 10:20].all()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


def _ann(tmp_path, models, name, **scan_kw):
    from annotate.engines.sam_onnx import OnnxSamEngine
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / name, **scan_kw)
    from hcdata.renders import load_scan
    views = load_scan(scan).view_names
    return Annotation(scan, OnnxSamEngine(*models), views=list(views), autosave=False, resume=False)


def _clicks(tmp_path, models, spill, monkeypatch, second=False):
    """Upper_Clothing clicks in full_000 (the hand sphere lies in front of the torso there): one
    on the torso 2-2.5 px from the hand, then (``second``) one on the hand."""
    from scipy import ndimage

    monkeypatch.setattr(reach, "SPILL", spill)
    ann = _ann(tmp_path, models, f"spill{int(spill)}{int(second)}")
    v = "full_000"
    px = ann.pixels(v)
    hand = px["alpha"] & (px["parts"] == F.HAND)
    torso = px["alpha"] & (px["parts"] == F.TORSO)
    dist = ndimage.distance_transform_edt(~hand)
    ys, xs = np.nonzero(torso & (dist >= 2.0) & (dist < 2.5))
    iy, ix = int(ys[0]), int(xs[0])
    ann.click(v, ix + 0.5, iy + 0.5, True, UC, propagate=False)
    pts = [(ix + 0.5, iy + 0.5)]
    if second:
        hy, hx = np.argwhere(hand & (ndimage.distance_transform_edt(hand) > 3))[0]
        ann.click(v, hx + 0.5, hy + 0.5, True, UC, propagate=False)
        pts.append((hx + 0.5, hy + 0.5))
    return ann.labels(v).copy(), px, pts, ann


def test_a_click_takes_no_class_nobody_pointed_at(tmp_path, models, monkeypatch):
    """The tiny decoder's disc around a torso point 2-2.5 px from the hand covers hand pixels too.
    With the rule, Upper_Clothing holds exactly the disc's pixels that the parts pass calls
    torso or nothing, or that lie within DISC·r0 of the point; the hand keeps the rest."""
    off, px, (p,), _ = _clicks(tmp_path, models, False, monkeypatch)
    on, *_ = _clicks(tmp_path, models, True, monkeypatch)
    parts = px["parts"]
    yy, xx = np.mgrid[0:96, 0:96]
    r = reach.DISC * edits.R_MIN * 96
    near = (xx + 0.5 - p[0]) ** 2 + (yy + 0.5 - p[1]) ** 2 <= r * r
    took_hand = (off == UC) & (parts == F.HAND)
    assert int(took_hand.sum()) >= 5  # without the rule the disc takes hand pixels
    allowed = np.isin(parts, [F.TORSO, 255]) | near
    assert np.array_equal(on == UC, (off == UC) & allowed)
    assert (on[took_hand & ~near] == F.HAND).all()


def test_a_click_on_the_other_class_lets_it_go(tmp_path, models, monkeypatch):
    """A second Upper_Clothing click on the hand: the hand is now pointed at, so the object may
    take hand pixels; what the first click gave stays Upper_Clothing."""
    one, *_ = _clicks(tmp_path, models, True, monkeypatch)
    two, px, _pts, _ = _clicks(tmp_path, models, True, monkeypatch, second=True)
    assert ((two == UC) & (px["parts"] == F.HAND)).sum() > ((one == UC) & (px["parts"] == F.HAND)).sum() + 20
    assert ((one == UC) & (two != UC)).sum() == 0


def test_pixels_per_metre_is_the_pinhole_scale():
    """fx / z: a 96-px view with a 45° field of view has fx = 96 / (2 tan 22.5°); its camera
    2.8 m out on +z sees the point (0.3, -0.2, 0.5) at depth 2.8 - 0.5, the camera on +x at
    2.8 - 0.3."""
    fx = 96 / (2 * np.tan(np.radians(22.5)))
    X = np.array([0.3, -0.2, 0.5])
    for az, depth in ((0, 2.3), (90, 2.5)):
        K, w2c = F.toy_camera(az, 96)
        cam = type("Cam", (), {"K": K, "w2c": w2c})()
        assert propagation.pixels_per_metre(cam, X) == pytest.approx(fx / depth, rel=1e-9)


def test_a_much_finer_view_gets_the_click_as_a_point(tmp_path, models):
    """A toy scan with a narrow view (15° field, 3.1× finer than the 45° ones): a lifted click
    on the hand in full_000 gives the other 45° views lifted entries and the narrow view a point
    where the hand's surface point projects (the toy's own projection), within 0.5 px."""
    ann = _ann(tmp_path, models, "fine", azimuths=(0, 90, 270), narrow=(0,))
    assert "near_000" in ann.views
    src = "full_000"
    px = ann.pixels(src)
    ys, xs = np.nonzero(px["alpha"] & (px["parts"] == F.HAND))
    k = len(ys) // 2
    x, y = xs[k] + 0.5, ys[k] + 0.5
    out = ann.click(src, x, y, True, F.HAND)
    kinds = {a["view"]: ("lift" if a.get("lift") else "point") for a in out["propagated"]}
    assert kinds.get("near_000") == "point"
    assert all(kinds[v] == "lift" for v in kinds if v != "near_000")
    q = next(p for p in ann.state["views"]["near_000"]["points"] if "from" in p)
    from annotate.views import consistency
    X = consistency.lift(px["cam"].K, px["cam"].w2c, px["depth"], x, y)
    ex, ey = F.project_world(ann.scan_dir, "near_000", X)
    assert abs(q["x"] - ex) < 0.5 and abs(q["y"] - ey) < 0.5


def test_every_view_gets_the_lifted_mask_without_the_rule(tmp_path, models, monkeypatch):
    monkeypatch.setattr(propagation, "LIFT_FINER", None)
    ann = _ann(tmp_path, models, "fine_off", azimuths=(0, 90, 270), narrow=(0,))
    px = ann.pixels("full_000")
    ys, xs = np.nonzero(px["alpha"] & (px["parts"] == F.HAND))
    k = len(ys) // 2
    out = ann.click("full_000", xs[k] + 0.5, ys[k] + 0.5, True, F.HAND)
    assert {a["view"] for a in out["propagated"] if a.get("lift")} >= {"near_000", "full_090"}


def test_a_click_keeps_what_its_object_already_held(tmp_path, models):
    """A box for Upper_Clothing around the hand in full_000 (a box is not cut: the decoder fills
    it, hand pixels included), then an Upper_Clothing click on the torso far from the hand,
    which points at the torso only: the hand pixels the object held stay Upper_Clothing."""
    from scipy import ndimage

    ann = _ann(tmp_path, models, "held", azimuths=(0,))
    v = "full_000"
    px = ann.pixels(v)
    hand = px["alpha"] & (px["parts"] == F.HAND)
    ys, xs = np.nonzero(hand)
    box = [float(xs.min()) - 2, float(ys.min()) - 2, float(xs.max()) + 3, float(ys.max()) + 3]
    ann.click(v, 0, 0, True, UC, box=box, propagate=False)
    before = (ann.labels(v) == UC) & hand
    assert before.sum() >= 0.8 * hand.sum()
    far = px["alpha"] & (px["parts"] == F.TORSO) & (ndimage.distance_transform_edt(~hand) > 12)
    ty, tx = np.argwhere(far)[len(np.argwhere(far)) // 2]
    ann.click(v, tx + 0.5, ty + 0.5, True, UC, propagate=False)
    after = (ann.labels(v) == UC) & hand
    assert (after | ~before).all()


def test_a_negative_click_never_grows_its_object(tmp_path, models, monkeypatch):
    """After the cut Upper_Clothing click next to the hand, a negative click on the torso inside
    the object: the re-decode (the decoder's disc minus the negative disc; a negative step is not
    spill-cut) would take the hand pixels the cut left out; shown within what the object held,
    the object only shrinks. Without edits.NEG_WITHIN it grows over the hand."""
    def after_negative(within: bool):
        monkeypatch.setattr(edits, "NEG_WITHIN", within)
        lab, px, (p,), ann = _clicks(tmp_path / f"neg{int(within)}", models, True, monkeypatch)
        before = lab == UC
        ys, xs = np.nonzero(before & (px["parts"] == F.TORSO))
        far = np.argmax((xs - p[0]) ** 2 + (ys - p[1]) ** 2)  # the object's torso pixel farthest from p
        ann.click("full_000", xs[far] + 0.5, ys[far] + 0.5, False, UC, propagate=False)
        return before, ann.labels("full_000") == UC, px

    before, on, px = after_negative(True)
    assert not (on & ~before).any() and on.sum() < before.sum()
    before_off, off, _ = after_negative(False)
    assert np.array_equal(before, before_off)
    assert ((off & ~before) & (px["parts"] == F.HAND)).sum() >= 3
