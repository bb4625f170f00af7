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
    """A click inside the region (d = 0) adds only what lies within r0 of it; no region, no
    zone (nothing to reach from: SAM's mask stands)."""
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
