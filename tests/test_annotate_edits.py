"""Pre-labels as editable starting masks (annotate/state/edits.py, issue 26), on the toy scan with
the tests' tiny SAM-shaped decoder: its masks are discs around positive points (and the box),
cut by discs around negative points, so every expected pixel below is computed by hand from
the fixture's radii (tests/_annot_fixtures.py), not by the code under test."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.engines.sam_onnx import OnnxSamEngine  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from hcdata.classes import CLASS_ID, IGNORE  # noqa: E402

HAIR, UPPER = CLASS_ID["Hair"], CLASS_ID["Upper_Clothing"]
V = "full_000"
HAT_CLICK = (47.5, 11.5)  # on the hat sphere (rows 8-15 at 96²)
COLLAR_CLICK = (47.5, 38.5)  # on the torso, just under the head


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


class Spy(OnnxSamEngine):
    """The engine, recording each decoder call's prompts."""

    def __init__(self, *a):
        super().__init__(*a)
        self.calls = []

    def predict(self, emb, coords, labels, mask_input=None, region=None, box=None):
        self.calls.append((np.array(coords), np.array(labels), None if mask_input is None
                           else np.array(mask_input), box))
        return super().predict(emb, coords, labels, mask_input, region, box=box)


def collar_scan(tmp_path, models, spy=False):
    """The toy scan with pre-labels that call the hat and a collar band of the torso Hair
    (what the garment prior did on the RenderPeople scan of issue 26)."""
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, (Spy if spy else OnnxSamEngine)(*models), autosave=False, resume=False)
    px = ann.pixels(V)
    a, parts = px["alpha"], px["parts"]
    pre = np.where(a, parts, 0).astype(np.uint8)
    band = np.zeros_like(a)
    band[36:42, :] = True
    band &= a & (parts == F.TORSO)
    pre[a & (parts == 255)] = HAIR
    pre[band] = HAIR
    for v in ann.views:
        ann.prelabels[v] = pre if v == V else np.where(ann.pixels(v)["alpha"], ann.pixels(v)["parts"], 0).astype(np.uint8)
    return ann, band


def test_negative_click_removes_prelabel_region_around_it(tmp_path, models, seeding):
    """The collar case: pre-label Hair on a band of the shirt, a positive Hair click on the head,
    then a negative Hair click on the band: the band's Hair goes around the point (more than a
    handful of pixels), not just what SAM's mask held there."""
    ann, band = collar_scan(tmp_path, models)
    assert (ann.labels(V)[band] == HAIR).all()
    ann.click(V, *HAT_CLICK, True, HAIR)
    before = int((ann.labels(V)[band] == HAIR).sum())
    ann.click(V, *COLLAR_CLICK, False, HAIR)
    lab = ann.labels(V)
    # the removal region: the largest single-point candidate at the negative point (radius 72
    # in the 1024 frame) that does not hold the positive hat click
    removed = F.expected_disc(96, 96, *COLLAR_CLICK, F.RADII[3]) & band
    assert removed.sum() > 40
    assert not (lab[removed] == HAIR).any()
    after = int((lab[band] == HAIR).sum())
    assert before - after >= int(removed.sum())
    # what it gave up is unlabelled (the pre-labels held Hair there and nothing lies beneath)
    assert (lab[removed] == IGNORE).all()
    # the positive click's pixel keeps its class
    assert lab[int(HAT_CLICK[1]), int(HAT_CLICK[0])] == HAIR


@pytest.fixture(params=[False, True], ids=["added", "seeded"])
def seeding(request, monkeypatch):
    from annotate.state import edits

    monkeypatch.setattr(edits, "SEED_WITH_PRELABEL", request.param)
    return request.param


def test_positive_click_prompts_with_prelabel_region(tmp_path, models, monkeypatch):
    """Seeded: the first click on a class the pre-labels hold is decoded with the class's region
    as the mask prompt (+ on it, − on the rest of the person, 256² over the 1024 frame) and its
    box; and the object then owns the region."""
    from annotate.state import edits

    monkeypatch.setattr(edits, "SEED_WITH_PRELABEL", True)
    ann, band = collar_scan(tmp_path, models, spy=True)
    ann.embedding(V)
    ann.engine.calls.clear()
    ann.click(V, *HAT_CLICK, True, HAIR, propagate=False)
    ann.labels(V)
    coords, labels, mi, box = ann.engine.calls[0]
    assert mi is not None and box is not None
    s = 1024 / 96 / 4  # image px -> low-res cells
    hat_cell = mi[int(11.5 * s), int(47.5 * s)]
    band_cell = mi[int(38.5 * s), int(47.5 * s)]
    face_cell = mi[int(25.5 * s), int(47.5 * s)]  # the head sphere: Face_Neck in the pre-labels
    assert hat_cell > 0 and band_cell > 0 and face_cell < 0
    assert [47.5, 11.5] in coords.tolist() and labels[-1] == 1
    # the box holds the pre-label region (hat rows 8.., band rows ..41)
    assert box[1] <= 8 and box[3] >= 42


def test_click_promises_hold_after_every_click(tmp_path, models, seeding):
    """After any click, the clicked pixel has the clicked class when positive and does not when
    negative (whatever the decoder answered, whatever lies above), seeded random clicks over
    four classes, strokes among them."""
    ann, _band = collar_scan(tmp_path, models)
    a = ann.pixels(V)["alpha"]
    ys, xs = np.nonzero(a)
    rng = np.random.default_rng(5)
    classes = [HAIR, F.TORSO, F.HEAD, UPPER]
    for i in range(24):
        k = int(rng.integers(len(ys)))
        x, y = xs[k] + 0.5, ys[k] + 0.5
        cls = classes[int(rng.integers(len(classes)))]
        positive = bool(rng.random() < 0.6)
        if i % 7 == 3:  # a stroke of another class right where the next click lands
            ann.stroke(V, classes[(classes.index(cls) + 1) % 4], 3.0, [[x - 2, y], [x + 2, y]])
        ann.click(V, x, y, positive, cls)
        lab = ann.labels(V)
        got = lab[int(y), int(x)]
        assert (got == cls) == positive, (i, x, y, cls, positive, got)


def test_later_stroke_wins_over_click(tmp_path, models):
    """A stroke made after a click, over its pixel, is the newer word: the click does not
    override it."""
    ann, _band = collar_scan(tmp_path, models)
    ann.click(V, 47.5, 60.5, True, F.TORSO, propagate=False)
    ann.stroke(V, UPPER, 2.0, [[46.5, 60.5], [48.5, 60.5]], lift=False)
    assert ann.labels(V)[60, 47] == UPPER


def test_changed_share_of_the_region_a_click_aimed_at():
    """The share is of the 4-connected region of the clicked pixel's label as it was shown:
    a 10×20 block of class 3 beside a diagonal neighbour (not 4-connected to it)."""
    from annotate.session import changed_share

    before = np.zeros((30, 30), np.uint8)
    before[5:15, 5:25] = 3  # 200 px
    before[15, 25] = 3  # touches the block's corner only
    after = before.copy()
    after[6, 6] = 7
    c = changed_share(before, after, 10.5, 10.5)
    assert (c["region"], c["pixels"], c["share"], c["little"]) == (200, 1, 0.005, True)
    after[7, 5:9] = 7  # 5 px of the block changed now: 2.5 %
    after[0, 0] = 7  # outside the region: counted in pixels, not in the share
    c = changed_share(before, after, 10.5, 10.5)
    assert (c["pixels"], c["share"], c["little"]) == (6, 0.025, False)


def test_lifted_box_yields_to_a_positive_click_outside_it(tmp_path, models):
    """A lifted mask's box bounds the decodes of its object in the target view only while the
    annotator's positive clicks there lie inside it (the tiny decoder paints the box, so the
    box's presence shows in the mask too)."""
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, Spy(*models), autosave=False, resume=False, prior=False)
    ann.click("full_000", 62.5, 60.5, True, F.TORSO)  # the torso beside the hand: lifted to full_090
    ann.labels("full_090")
    lifted_box = ann.engine.calls[-1][3]
    assert lifted_box is not None
    inside = ((lifted_box[0] + lifted_box[2]) / 2, (lifted_box[1] + lifted_box[3]) / 2)
    ann.click("full_090", *inside, True, F.TORSO, propagate=False)
    ann.labels("full_090")
    assert ann.engine.calls[-1][3] is not None
    ys, xs = np.nonzero(ann.pixels("full_090")["alpha"])
    far = max(zip(xs, ys), key=lambda p: max(lifted_box[0] - p[0], p[0] - lifted_box[2],
                                             lifted_box[1] - p[1], p[1] - lifted_box[3]))
    assert not (lifted_box[0] <= far[0] + 0.5 <= lifted_box[2] and lifted_box[1] <= far[1] + 0.5 <= lifted_box[3])
    ann.click("full_090", far[0] + 0.5, far[1] + 0.5, True, F.TORSO, propagate=False)
    ann.labels("full_090")
    assert ann.engine.calls[-1][3] is None


def test_a_carried_change_is_undone_in_one_view_only(tmp_path, models):
    """drop_carried takes back the lifted mask in one target view and leaves the source and the
    other targets as they were; it is an edit of that view, so undo there brings it back."""
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False, prior=False)
    ann.click("full_000", 62.5, 60.5, True, UPPER)
    lifted = {v: ann.labels(v).copy() for v in ann.views}
    assert (lifted["full_090"] == UPPER).sum() > 20
    out = ann.drop_carried("full_090")
    assert out["from"] == "full_000"
    assert not (ann.labels("full_090") == UPPER).any()
    for v in ("full_000", "full_180"):
        np.testing.assert_array_equal(ann.labels(v), lifted[v])
    ann.undo("full_090")
    np.testing.assert_array_equal(ann.labels("full_090"), lifted["full_090"])
    assert ann.drop_carried("full_000") is None  # nothing was carried into the source


def test_removal_splits_a_candidate_between_the_points(monkeypatch):
    """A 40×40 person; candidates: the top half (rows 0-19) and a 3×3 block around the negative
    point (27.5, 10.5). The top half holds the object's positive point (13.5, 10.5), 14 px away:
    without SPLIT it is passed over and the block is removed; with it, the top half is cut to
    the pixels strictly nearer the negative point (by hand: the columns whose centre lies right
    of x = 20.5; column 20 is equidistant and stays) and, with SPLIT_NEAR, within 14 px of it
    (dx = col - 27 in -6..12, dy = row - 10 in -10..9, dx² + dy² ≤ 196: by hand per row
    16 + 17 + 18 + 19 + 13·19 + 19 + 18 + 17 = 371 px, within the cap of half the person);
    without SPLIT_NEAR, all of columns 21-39 of rows 0-19 (380 px)."""
    from annotate.state import edits

    alpha = np.ones((40, 40), bool)
    top = np.zeros_like(alpha)
    top[:20] = True
    block = np.zeros_like(alpha)
    block[9:12, 26:29] = True
    neg, keep = (27.5, 10.5), ((13.5, 10.5),)
    expect = np.zeros_like(alpha)
    for row in range(20):
        for col in range(21, 40):  # pixel centres (col + 0.5, row + 0.5)
            expect[row, col] = (col - 27) ** 2 + (row - 10) ** 2 <= 14 ** 2
    assert int(expect.sum()) == 371
    got = edits.removal_region([top, block], *neg, keep, alpha)
    assert np.array_equal(got, expect)
    assert not got[10, 13]  # the positive point's pixel stays
    monkeypatch.setattr(edits, "SPLIT_NEAR", False)
    half = np.zeros_like(alpha)
    half[:20, 21:] = True
    assert np.array_equal(edits.removal_region([top, block], *neg, keep, alpha), half)
    monkeypatch.setattr(edits, "SPLIT", False)
    assert np.array_equal(edits.removal_region([top, block], *neg, keep, alpha), block)
    # no positive point: the larger candidate holding the point, whole
    assert np.array_equal(edits.removal_region([top, block], *neg, (), alpha), top)


@pytest.mark.parametrize("split", [True, False])
def test_a_negative_click_next_to_a_positive_one_takes_its_side(tmp_path, models, monkeypatch, split):
    """The collar scan: Hair clicks on the hat and on the band at P = (40.5, 38.5), then a
    negative Hair click at N = (45.5, 38.5), 5 px from P. Of the decoder's discs around N, the
    one of radius 72 (6.75 px at 96²) holds P. Split, it is cut to the pixels nearer N than
    both positive points (by hand: x > 43 on the band's rows) and within |NP| = 5 px of N
    (SPLIT_NEAR), and removed, larger than the radius-48 disc (4.5 px) that does not hold P;
    without SPLIT, that smaller disc is removed and the rest of the split region keeps Hair."""
    from annotate.state import edits

    monkeypatch.setattr(edits, "SPLIT", split)
    ann, band = collar_scan(tmp_path, models)
    P, N = (40.5, 38.5), (45.5, 38.5)
    ann.click(V, *HAT_CLICK, True, HAIR)
    ann.click(V, *P, True, HAIR)
    ann.click(V, *N, False, HAIR)
    lab = ann.labels(V)
    xx = np.arange(96)[None, :] + 0.5
    yy = np.arange(96)[:, None] + 0.5
    near = (xx - N[0]) ** 2 + (yy - N[1]) ** 2 <= 5.0 ** 2
    side = F.expected_disc(96, 96, *N, F.RADII[3]) & (xx > 43.0) & near & band
    small = F.expected_disc(96, 96, *N, F.RADII[2]) & band
    assert int((side & ~small).sum()) >= 3
    assert not (lab[side if split else small] == HAIR).any()
    assert (lab[side & ~small] == HAIR).any() != split
    assert lab[int(P[1]), int(P[0])] == HAIR  # the positive point keeps its class
