"""A positive click's reach from its class's pre-label region (annotate/state/reach.py, issue 26):
hand-made masks with the zone counted by hand, and the toy scan with the tests' tiny SAM-shaped
decoder (discs around the points), checked against scipy's exact distance transform."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from hcdata.classes import CLASS_ID  # noqa: E402

from annotate.engines import Prediction  # noqa: E402
from annotate.state import edits, reach  # noqa: E402


def test_zone_next_to_region_counted_by_hand():
    """Region: columns 0-9 of a 40×30 grid. A click at pixel (row 10, col 12) lies 3 px from it;
    with r0 = 1 the zone adds columns 10-16 (distance ≤ 2·3 + 1 = 7) within 4·(3 + 1) = 16 px
    of the click: (col - 12)² + (row - 10)² ≤ 256, rows 0-25 for every one of those columns
    (|col - 12| ≥ 1: (row - 10)² ≤ 255) and row 26 too in column 12."""
    region = np.zeros((40, 30), bool)
    region[:, :10] = True
    z = reach.zone(region, [(12.5, 10.5)], 1.0)
    expect = region.copy()
    expect[0:26, 10:17] = True
    expect[26, 12] = True
    assert z.sum() == expect.sum() == 400 + 26 * 7 + 1
    assert np.array_equal(z, expect)


def test_zone_inside_region_and_empty_region():
    """A click inside the region (d = 0) adds only what lies within r0 of it; no region and no
    pre-label map, no zone (nothing to reach from: SAM's mask stands)."""
    region = np.zeros((20, 20), bool)
    region[5:10, 5:10] = True
    z = reach.zone(region, [(7.5, 7.5)], 1.0)
    # within 1 px of the region and within 4 px of the click: the 4-neighbours ring around it
    ring = np.zeros_like(region)
    ring[4, 5:10] = ring[10, 5:10] = ring[5:10, 4] = ring[5:10, 10] = True
    assert np.array_equal(z, region | ring)
    assert reach.zone(np.zeros((20, 20), bool), [(7.5, 7.5)], 1.0) is None


def test_cut_adds_the_cut_candidate_and_chooses_it():
    h = w = 16
    full = np.ones((h, w), bool)
    half = np.zeros((h, w), bool)
    half[:, :8] = True
    low = np.zeros((2, 256, 256), np.float32)
    pred = Prediction([half, full], [0.9, 0.8], low, 1)
    out = edits.cut_to(pred, half, full, "sam")
    assert out.n == 3 and out.best == 2
    assert np.array_equal(out.mask(2), half) and np.array_equal(out.mask(1), full)
    assert out.low_res.shape == (3, 256, 256)
    # the mask prompt of the cut candidate: + on its cells, − on the rest of the frame
    assert out.low_res[2][0, 0] > 0 and out.low_res[2][0, 255] < 0
    inside = edits.cut_to(Prediction([half, full], [0.9, 0.8], low, 0), half, full, "sam")
    assert inside.n == 2 and inside.best == 0  # nothing to cut: SAM's answer as it was


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


def _labels_after_click(tmp_path, models, limit, monkeypatch):
    from annotate.engines.sam_onnx import OnnxSamEngine
    from annotate.session import Annotation

    monkeypatch.setattr(reach, "LIMIT", limit)
    scan = F.make_toy_scan(tmp_path / ("on" if limit else "off"))
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False)
    v = "full_000"
    px = ann.pixels(v)
    head = px["alpha"] & (px["parts"] == F.HEAD)
    torso = px["alpha"] & (px["parts"] == F.TORSO)
    dist = ndimage.distance_transform_edt(~head)
    # the torso pixel nearest the middle column at 2-2.5 px from the head, below it
    ys, xs = np.nonzero(torso & (dist >= 2.0) & (dist < 2.5) & (np.arange(96)[:, None] > 30))
    k = int(np.argmin(np.abs(xs - 47.5)))
    iy, ix = int(ys[k]), int(xs[k])
    ann.click(v, ix + 0.5, iy + 0.5, True, F.HEAD, propagate=False)
    return ann.labels(v).copy(), head, dist, (ix + 0.5, iy + 0.5), float(dist[iy, ix])


def test_positive_click_next_to_its_class_grows_it_only_so_far(tmp_path, models, monkeypatch):
    """A Face_Neck click on the torso d = 2-2.5 px under the head: without the reach the tiny decoder's
    disc takes torso pixels up to ~9 px below the head; with it, only those within 2·d + r0 of
    the head (scipy's distance transform) and 4·(d + r0) of the click; the rest stays Torso."""
    off, head, dist, (x, y), d = _labels_after_click(tmp_path, models, False, monkeypatch)
    on, *_ = _labels_after_click(tmp_path, models, True, monkeypatch)
    r0 = edits.R_MIN * 96
    yy, xx = np.mgrid[0:96, 0:96]
    zone = head | ((dist <= 2 * d + r0) & ((xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= (4 * (d + r0)) ** 2))
    grown_off = (off == F.HEAD) & ~head
    assert int((grown_off & ~zone).sum()) >= 5  # the decoder's disc reaches past the zone (9 px)
    assert np.array_equal(on == F.HEAD, (off == F.HEAD) & zone)
    assert (on[(off == F.HEAD) & ~zone] == F.TORSO).all()
    assert on[int(y), int(x)] == F.HEAD  # the click's promise



def test_a_negative_click_re_decodes_within_what_the_object_held(tmp_path, models, monkeypatch):
    """After the limited positive click, a negative click on the torso 2 px left of it: its
    re-decode is not cut to the reach, but shown within the mask the object held
    (edits.within), so nothing beyond the zone shows; without edits.NEG_WITHIN the tiny
    decoder's disc beyond the reach shows again (the re-decode is SAM's own). The negative
    point's pixel is not Face_Neck either way."""
    from annotate.engines.sam_onnx import OnnxSamEngine
    from annotate.session import Annotation

    off, head, dist, (x, y), d = _labels_after_click(tmp_path, models, False, monkeypatch)
    monkeypatch.setattr(reach, "LIMIT", True)
    r0 = edits.R_MIN * 96
    yy, xx = np.mgrid[0:96, 0:96]
    zone = head | ((dist <= 2 * d + r0) & ((xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= (4 * (d + r0)) ** 2))
    for within in (True, False):
        monkeypatch.setattr(edits, "NEG_WITHIN", within)
        scan = F.make_toy_scan(tmp_path / f"neg{int(within)}")
        ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False)
        v = "full_000"
        ann.click(v, x, y, True, F.HEAD, propagate=False)
        assert not ((ann.labels(v) == F.HEAD) & ~zone).any()
        nx, ny = x - 2.0, y
        ann.click(v, nx, ny, False, F.HEAD, propagate=False)
        lab = ann.labels(v)
        assert lab[int(ny), int(nx)] != F.HEAD
        assert ((lab == F.HEAD) & ~zone).any() != within


def test_reach_source_by_hand():
    """A chain headed by a lifted mask (or the pre-label region) reaches from the pre-label
    region together with what the object showed; a chain that starts with a click from the
    pre-label region alone; with nothing held, the region alone."""
    region = np.zeros((4, 4), bool)
    region[0, 0] = True
    held = np.zeros((4, 4), bool)
    held[3, 3] = True
    click = ((1.5, 1.5, True),)
    assert reach.reach_source(click, region, held) is region
    for head in (("lift", 0), ("pre", 3)):
        out = reach.reach_source((head,) + click, region, held)
        assert np.array_equal(out, region | held)
        assert reach.reach_source((head,) + click, None, held) is held
        assert reach.reach_source((head,) + click, region, None) is region
    assert not reach.applies((("box", (0, 0, 1, 1)),) + click)
    assert reach.applies((("lift", 0),) + click) and reach.applies(click)


SIZE = 192  # the decoder's smaller disc (4.5 px) then reaches past a 1-px click's band


def _lifted_then_grown(tmp_path, models, headed, monkeypatch):
    """A Face_Neck click on the head in full_000, lifted into full_090; then in full_090 a
    Face_Neck click on the torso 1-1.5 px below what the view shows as Face_Neck: the click
    joins the lifted object (a chain headed by the lifted mask)."""
    from annotate.engines.sam_onnx import OnnxSamEngine
    from annotate.session import Annotation

    monkeypatch.setattr(reach, "HEADED", headed)
    scan = F.make_toy_scan(tmp_path / f"headed{int(headed)}", size=SIZE)
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False)
    src = ann.pixels("full_000")
    ys, xs = np.nonzero(src["alpha"] & (src["parts"] == F.HEAD))
    mid = int(np.median(ys))  # 4 px in from the head's edge that full_090 sees
    ann.click("full_000", xs[ys == mid].max() - 4 + 0.5, mid + 0.5, True, F.HEAD)
    v = "full_090"
    ((_key, pts),) = ann.objects(v)
    assert ann.object_chain(v, pts)[0][0] == "lift"
    px = ann.pixels(v)
    shown = ann.labels(v) == F.HEAD
    source = (px["alpha"] & (px["parts"] == F.HEAD)) | shown
    dist = ndimage.distance_transform_edt(~source)
    torso = px["alpha"] & (px["parts"] == F.TORSO)
    ys, xs = np.nonzero(torso & ~shown & (dist >= 1.0) & (dist < 1.5) & (np.arange(SIZE)[:, None] > SIZE // 3))
    j = int(np.argmin(np.abs(xs - SIZE / 2)))
    iy, ix = int(ys[j]), int(xs[j])
    ann.click(v, ix + 0.5, iy + 0.5, True, F.HEAD, propagate=False)
    ((_key, pts),) = ann.objects(v)
    assert [c[0] for c in ann.object_chain(v, pts)] == ["lift", ix + 0.5]  # the click joined it
    return ann.labels(v).copy(), source, dist, (ix + 0.5, iy + 0.5), float(dist[iy, ix])


def test_a_click_on_a_lifted_object_grows_it_only_so_far(tmp_path, models, monkeypatch):
    """The reach of a click that joins a lifted object is measured from the class's pre-label
    region together with the lifted mask the view showed (scipy's distance transform of their
    union): within 2·d + r0 of it and 4·(d + r0) of the click; without HEADED the tiny
    decoder's disc takes torso pixels beyond."""
    off, source, dist, (x, y), d = _lifted_then_grown(tmp_path, models, False, monkeypatch)
    on, *_ = _lifted_then_grown(tmp_path, models, True, monkeypatch)
    r0 = edits.R_MIN * SIZE
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    zone = source | ((dist <= 2 * d + r0) & ((xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= (4 * (d + r0)) ** 2))
    assert int(((off == F.HEAD) & ~zone).sum()) >= 5
    assert np.array_equal(on == F.HEAD, (off == F.HEAD) & zone)
    assert on[int(y), int(x)] == F.HEAD


def test_piece_depth_against_scipy():
    """How deep a pixel lies in its pre-label piece: scipy's exact distance transform of the
    piece padded by one pixel of another value (the frame's edge), read at the pixel."""
    rng = np.random.default_rng(5)
    pre = rng.integers(0, 3, (30, 40)).astype(np.uint8)
    pre[5:25, 8:30] = 7  # one large piece, so depths beyond 1 occur
    pre[12:15, 10:28] = 2
    for iy, ix in [(0, 0), (7, 9), (20, 20), (13, 15), (29, 39), (10, 29)]:
        same = np.pad(pre == pre[iy, ix], 1)
        want = ndimage.distance_transform_edt(same)[iy + 1, ix + 1]
        assert reach.piece_depths(pre, int(pre[iy, ix]))[iy, ix] == pytest.approx(want, abs=1e-4)
    # by hand: the middle of a 3-row strip lies 2 px from the rows either side
    assert reach.piece_depths(pre, 2)[13, 15] == pytest.approx(2.0, abs=1e-4)


def test_a_far_click_reaches_only_as_far_as_its_piece_is_wide(monkeypatch):
    """Region: columns 0-9 of a 40×60 grid; the point (row 20, col 42) lies 33 px from it, in
    a 5-column pre-label piece (columns 40-44), 3 px deep. With r0 = 1 the band (2·33 + 1)
    covers the grid, so the zone is the region and the disc of 4·(3 + 1) = 16 px around the
    point (not 4·(33 + 1)); without FAR, or without the pre-label map, the whole grid."""
    region = np.zeros((40, 60), bool)
    region[:, :10] = True
    pre = np.full((40, 60), 3, np.uint8)
    pre[:, 40:45] = 7
    p = (42.5, 20.5)
    yy, xx = np.mgrid[0:40, 0:60]
    disc = (xx + 0.5 - p[0]) ** 2 + (yy + 0.5 - p[1]) ** 2 <= 16 ** 2
    assert np.array_equal(reach.zone(region, [p], 1.0, pre), region | disc)
    assert reach.zone(region, [p], 1.0).all()
    monkeypatch.setattr(reach, "FAR", False)
    assert reach.zone(region, [p], 1.0, pre).all()


def test_the_session_bounds_far_clicks_by_the_views_pre_labels(tmp_path, models, monkeypatch):
    """The session hands the view's pre-label map (the toy's parts pass) to the reach."""
    seen = []
    zone = reach.zone

    def spy(region, points, r0, pre=None):
        seen.append(pre)
        return zone(region, points, r0, pre)

    monkeypatch.setattr(reach, "zone", spy)
    _labels_after_click(tmp_path, models, True, monkeypatch)
    assert seen and all(s is not None for s in seen)
    from hcdata.renders import load_scan
    toy = load_scan(tmp_path / "on" / "toy")
    alpha = toy.read("full_000", "alpha") > 0
    assert np.array_equal(seen[-1][alpha], toy.read("full_000", "parts")[alpha])


def test_a_click_for_a_class_the_view_does_not_show_keeps_its_pieces_disc(monkeypatch):
    """No region of the class in the view (BARE): the point is infinitely far from it, so the
    zone is the disc of 4·(e + r0) alone, e its depth in its pre-label piece. The point (row
    20, col 42) lies 3 px deep in columns 40-44: with r0 = 1 a 16 px disc; without BARE or
    without the pre-label map, no zone (SAM's mask stands)."""
    pre = np.full((40, 60), 3, np.uint8)
    pre[:, 40:45] = 7
    p = (42.5, 20.5)
    yy, xx = np.mgrid[0:40, 0:60]
    disc = (xx + 0.5 - p[0]) ** 2 + (yy + 0.5 - p[1]) ** 2 <= 16 ** 2
    empty = np.zeros((40, 60), bool)
    assert np.array_equal(reach.zone(empty, [p], 1.0, pre), disc)
    assert reach.zone(empty, [p], 1.0) is None
    monkeypatch.setattr(reach, "BARE", False)
    assert reach.zone(empty, [p], 1.0, pre) is None


def _bare_click(tmp_path, models, bare, monkeypatch):
    """A Left_Upper_Arm click (a class the toy's pre-labels never give) on a torso pixel 1-1.5 px
    deep in the torso piece, at 192² (the decoder's disc, 9 px, is wider than that reach)."""
    from annotate.engines.sam_onnx import OnnxSamEngine
    from annotate.session import Annotation

    monkeypatch.setattr(reach, "BARE", bare)
    scan = F.make_toy_scan(tmp_path / f"bare{int(bare)}", size=SIZE)
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False)
    v = "full_000"
    px = ann.pixels(v)
    torso = px["alpha"] & (px["parts"] == F.TORSO)
    depth = ndimage.distance_transform_edt(np.pad(torso, 1))[1:-1, 1:-1]
    ys, xs = np.nonzero(torso & (depth >= 1.0) & (depth < 1.5) & (np.arange(SIZE)[:, None] > SIZE // 2))
    j = int(np.argmin(np.abs(xs - SIZE / 2)))  # the torso's lower edge, middle column
    iy, ix = int(ys[j]), int(xs[j])
    arm = CLASS_ID["Left_Upper_Arm"]
    assert not (ann.base_labels(v) == arm).any()
    ann.click(v, ix + 0.5, iy + 0.5, True, arm, propagate=False)
    return ann.labels(v) == arm, (ix + 0.5, iy + 0.5), float(depth[iy, ix])


def test_a_click_for_a_class_the_view_does_not_show_reaches_as_far_as_its_piece_is_deep(
        tmp_path, models, monkeypatch):
    """The session limits such a click (object 0, no pre-label region of its class) to the disc
    of 4·(e + r0) around it, e from scipy's exact distance transform of the padded torso
    piece; without BARE the tiny decoder's disc takes pixels beyond it."""
    off, (x, y), e = _bare_click(tmp_path, models, False, monkeypatch)
    on, *_ = _bare_click(tmp_path, models, True, monkeypatch)
    r = 4 * (e + edits.R_MIN * SIZE)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    disc = (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= r * r
    assert int((off & ~disc).sum()) >= 5
    assert np.array_equal(on, off & disc)
    assert on[int(y), int(x)]
