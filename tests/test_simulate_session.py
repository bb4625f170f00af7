"""The scan-level annotators (annotate/simulate/: the gain oracle, the plain annotator): its gains against the mIoU recomputed
from scratch, its click rule on masks with known interior points, and a run through the real
session on the toy scan."""
from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.engines import OnnxSamEngine  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from annotate.simulate import Truth, confusion, miou, simulate_session  # noqa: E402
from annotate.simulate.oracle import _regions, next_scan_click  # noqa: E402
from hcdata.classes import CLASS_ID, IGNORE  # noqa: E402


def miou_by_hand(gt: dict, maps: dict) -> float:
    """Mean over ground-truth classes of |gt ∩ map| / |gt ∪ map|, pixels of all views pooled."""
    g = np.concatenate([m[m != IGNORE] for m in gt.values()])
    p = np.concatenate([maps[v][gt[v] != IGNORE] for v in gt])
    return float(np.mean([((g == c) & (p == c)).sum() / ((g == c) | (p == c)).sum() for c in np.unique(g)]))


def blobs(rng, shape, classes, n=12):
    m = np.full(shape, classes[0], np.uint8)
    for _ in range(n):
        y, x = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        h, w = rng.integers(1, 7, size=2)
        m[y:y + h, x:x + w] = rng.choice(classes)
    return m


def test_region_gain_is_the_exact_change_of_scan_miou():
    rng = np.random.default_rng(5)
    shape = (24, 30)
    gt = {v: blobs(rng, shape, [1, 2, 3, 4]) for v in ("a", "b")}
    gt["a"][:3] = IGNORE  # not scored
    maps = {v: blobs(rng, shape, [1, 2, 3, 5, IGNORE]) for v in gt}  # 5: a class not in the truth
    truth = Truth(gt, {v: gt[v] != IGNORE for v in gt})
    conf = confusion(truth, maps)
    assert miou(conf) == pytest.approx(miou_by_hand(gt, maps), abs=1e-12)
    import cv2

    checked = 0
    for v in gt:
        err = lambda g, v=v: (truth.valid[v] & (gt[v] == g) & (maps[v] != g), maps[v])  # noqa: E731
        for gain, g, k, _first in _regions(conf, err, [1, 2, 3, 4]):
            _n, comp, _s, _c = cv2.connectedComponentsWithStats(err(g)[0].astype(np.uint8), connectivity=8)
            fixed = dict(maps)
            fixed[v] = np.where(comp == k, g, maps[v]).astype(np.uint8)
            assert gain == pytest.approx(miou_by_hand(gt, fixed) - miou_by_hand(gt, maps), abs=1e-12)
            checked += 1
    assert checked > 20


class FakeAnn:
    """What next_scan_click reads of a session: the views and the objects' overlap order."""

    def __init__(self, views, crops=()):
        self.views, self._crops = views, list(crops)

    def objects(self, view):
        return [(k, []) for k, _c, _crop in self._crops]

    @staticmethod
    def object_key(cls, obj=0):
        return f"{cls}:{obj}"

    def mask_crops(self, view):
        return [(k, c, crop, 0, 1) for k, c, crop in self._crops]


def test_click_goes_where_the_scan_gains_most_at_the_interior_most_pixel():
    # Class 1 is large (a 7×7 miss of it gains little), class 2 small (its 3×3 miss is most
    # of it): mean IoU favours the small class; the click lands on the 3×3 square's centre.
    gt = np.full((20, 20), 1, np.uint8)
    gt[2:5, 12:15] = 2  # class 2: 9 pixels, all shown as 1
    gt[15:18, 2:5] = 2  # and 9 more, shown right
    lab = gt.copy()
    lab[2:5, 12:15] = 1
    lab[8:15, 2:9] = 3  # a 7×7 patch of class 1 shown as 3 (a class not in the truth)
    truth = Truth({"v": gt}, {"v": np.ones_like(gt, bool)})
    c = next_scan_click(FakeAnn(["v"]), truth, {"v": lab})
    # by hand: class 1 has 382 pixels, 333 of them shown as 1, and 9 pixels of class 2 shown
    # as 1 (IoU 333/391); class 2 IoU 9/18. Fixing the 3×3: class 2 -> 1, class 1 -> 333/382.
    # Fixing the 7×7: class 1 -> 382/391 (0.125, against 0.52 for the 3×3; mean over 2 classes)
    assert (c.view, c.x, c.y, c.positive, c.cls) == ("v", 13.5, 3.5, True, 2)
    assert c.gain == pytest.approx((0.5 + 333 / 382 - 333 / 391) / 2, abs=1e-12)
    again = next_scan_click(FakeAnn(["v"]), truth, {"v": lab}, made=[("v", 2, True, 13.5, 3.5)])
    assert (again.x, again.y, again.cls) == (5.5, 11.5, 1)  # the click is not repeated


def test_a_mask_above_the_class_gets_a_negative_click():
    from annotate.state.compose import Crop

    gt = np.full((12, 12), 1, np.uint8)
    gt[:, 6:] = 2
    lab = gt.copy()
    lab[3:8, 1:6] = 2  # class 2's mask spills over class 1: a 5×5 square, centre (5, 3)
    spill = np.zeros_like(gt, bool)
    spill[3:8, 1:12] = True
    ann = FakeAnn(["v"], [("1:0", 1, Crop(gt == 1)), ("2:0", 2, Crop(spill))])  # 2 lies above 1
    truth = Truth({"v": gt}, {"v": np.ones_like(gt, bool)})
    c = next_scan_click(ann, truth, {"v": lab})
    assert (c.x, c.y, c.positive, c.cls) == (3.5, 5.5, False, 2)
    below = FakeAnn(["v"], [("2:0", 2, Crop(spill)), ("1:0", 1, Crop(gt == 1))])
    c = next_scan_click(below, truth, {"v": lab})  # 1 lies above 2: a positive 1 shows
    assert (c.positive, c.cls) == (True, 1)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


def toy_truth(ann):
    gt, alpha = {}, {}
    for v in ann.views:
        parts = ann.pixels(v)["parts"]
        alpha[v] = ann.pixels(v)["alpha"]
        gt[v] = np.where(parts == 255, CLASS_ID["Hair"], parts).astype(np.uint8)  # the hat: hair
    return Truth.from_maps(gt, alpha)


@pytest.mark.parametrize("undo", [True, False])
def test_session_run_through_the_real_tool(models, tmp_path, undo):
    scan = F.make_toy_scan(tmp_path / "renders", size=64, azimuths=(0, 90, 180, 270))
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, prior=False, resume=False)
    truth = toy_truth(ann)
    seen = []

    steps = []

    def on_click(c, score):
        seen.append((c, score, [dict(ann.objects(v)) for v in ann.views]))

    def on_step(c, before, after, reply):  # before the undo: what the click did
        steps.append((miou_by_hand(truth.gt, before), miou_by_hand(truth.gt, after), reply))

    run = simulate_session(ann, truth, target=0.99, cap=12, undo=undo, on_click=on_click, on_step=on_step)
    assert len(run.clicks) == len(run.curve) - 1 == len(seen) == len(steps) > 0
    for i, (b, a, reply) in enumerate(steps):  # the maps before and after each click, by hand
        assert b == pytest.approx(run.curve[i]) and isinstance(reply, dict)
        assert a == pytest.approx(run.curve[i + 1]) or (run.clicks[i].undone and a < b)
    assert run.curve[-1] > run.curve[0] + 0.2
    # The curve is the scan mIoU of what the tool shows, recomputed here from the label maps.
    assert run.curve[-1] == pytest.approx(miou_by_hand(truth.gt, {v: ann.labels(v) for v in ann.views}))
    if undo:
        assert all(b >= a for a, b in zip(run.curve, run.curve[1:]))  # a worse click was undone
        for i, c in enumerate(run.clicks):
            if c.undone:  # the prompts are back to what they were before the click
                before = seen[i - 1][2] if i else [{} for _ in ann.views]
                assert seen[i][2] == before
    assert run.noc(0.0, 12) == 0 and run.noc(1.01, 12) == 12


class OverreachingSession(FakeAnn):
    """A session whose every click paints columns 3.. (SAM taking the whole garment for a
    button), with undo."""

    def __init__(self, start):
        super().__init__(["v"])
        self.stack = [start]

    def labels(self, view):
        return self.stack[-1]

    def click(self, view, x, y, positive, cls, **kw):
        lab = self.stack[-1].copy()
        lab[:, 3:] = cls
        self.stack.append(lab)

    def undo(self, view=None):
        self.stack.pop()


def test_a_click_that_makes_the_scan_worse_is_undone_and_the_class_given_up():
    from annotate.simulate.oracle import GIVE_UP

    gt = np.full((12, 12), 1, np.uint8)
    for y in (0, 4, 8):
        gt[y:y + 3, 8:11] = 2  # three 3×3 of class 2; the tool answers any click with 108 pixels
    truth = Truth({"v": gt}, {"v": np.ones_like(gt, bool)})
    start = np.ones_like(gt)
    s = OverreachingSession(start)
    run = simulate_session(s, truth, target=0.99, cap=10)
    base = (117 / 144 + 0) / 2
    assert run.curve == pytest.approx([base] * (GIVE_UP + 1))  # each try counted, none kept
    assert [c.undone for c in run.clicks] == [True] * GIVE_UP and len(s.stack) == 1
    assert run.noc(0.9, 10) == 10
    s = OverreachingSession(start)
    run = simulate_session(s, truth, target=0.99, cap=3, undo=False)
    worse = (36 / 117 + 27 / 108) / 2
    assert run.curve[1] == pytest.approx(worse) and len(run.clicks) == 3


def test_stroke_over_a_band_covers_it_with_the_tools_own_brush():
    from annotate.simulate.oracle import stroke_over
    from annotate.state.compose import stroke_mask

    band = np.zeros((16, 40), bool)
    band[6:9, 5:35] = True  # 3 px tall: half width 1.5
    r, pts = stroke_over(band)
    assert r == pytest.approx(1.5)
    assert all(y == 7.5 for _x, y in pts) and pts[0][0] < 7 and pts[-1][0] > 33
    painted = stroke_mask({"radius": r, "points": pts}, band.shape)
    assert (painted & band).sum() == band.sum() and (painted & ~band).sum() <= 4  # the end caps
    r1, pts1 = stroke_over(np.pad(np.ones((1, 1), bool), 3))  # one pixel: a dab
    assert (r1, pts1) == (0.5, [[3.5, 3.5]])


class BrushSession(OverreachingSession):
    def stroke(self, view, cls, radius, points, lift=False):
        from annotate.state.compose import stroke_mask

        lab = self.stack[-1].copy()
        lab[stroke_mask({"radius": radius, "points": points}, lab.shape)] = cls
        self.stack.append(lab)
        self.strokes_lifted = lift


def test_a_class_given_up_on_clicks_is_painted_with_the_brush():
    from annotate.simulate import ScanStroke
    from annotate.simulate.oracle import GIVE_UP

    gt = np.full((12, 12), 1, np.uint8)
    for y in (0, 4, 8):
        gt[y:y + 3, 8:11] = 2
    truth = Truth({"v": gt}, {"v": np.ones_like(gt, bool)})
    s = BrushSession(np.ones_like(gt))
    run = simulate_session(s, truth, target=0.99, cap=10, brush=True)
    kinds = [isinstance(c, ScanStroke) for c in run.clicks]
    assert kinds == [False] * GIVE_UP + [True] * 3  # clicks undone, then one stroke per square
    assert run.strokes == 3 and run.curve[-1] == 1.0 and s.strokes_lifted
    assert run.noc(0.99, 10) == GIVE_UP + 3


def _fake_ann(views, points=None):
    return types.SimpleNamespace(views=views, state={"views": {v: {"points": (points or {}).get(v, [])}
                                                               for v in views}})


def test_plain_annotator_clicks_the_largest_4_connected_wrong_region():
    """Two diagonal 5×5 squares touching at a corner are one region 8-connected (50 px) but two
    4-connected (25 each); a 6×6 square (36 px) in the second view is then the largest: the
    click lands on its interior-most pixel (hand: the centre 2×2 block's first pixel, row-major)."""
    from annotate.simulate.plain import PlainAnnotator

    gt = {v: np.zeros((20, 20), np.uint8) for v in ("a", "b")}
    lab = {v: np.zeros((20, 20), np.uint8) for v in ("a", "b")}
    gt["a"][2:7, 2:7] = 5
    gt["a"][7:12, 7:12] = 5
    gt["b"][10:16, 3:9] = 7
    truth = Truth.from_maps(gt, {v: np.ones((20, 20), bool) for v in gt})
    c = PlainAnnotator().next(_fake_ann(["a", "b"]), truth, lab)
    assert (c.view, c.cls, c.positive) == ("b", 7, True)
    assert (c.x, c.y) == (5.5, 12.5)  # pixel (row 12, col 5): first of the centre block


def test_plain_annotator_negative_where_the_shown_class_was_clicked_in_that_view():
    """The region shows class 3 where it should be 5: a positive 5 unless 3 was clicked there
    (its own point; a lifted entry does not count)."""
    from annotate.simulate.plain import PlainAnnotator

    gt = {"a": np.full((9, 9), 5, np.uint8)}
    lab = {"a": np.full((9, 9), 3, np.uint8)}
    truth = Truth.from_maps(gt, {"a": np.ones((9, 9), bool)})
    lifted = {"a": [{"lift": {"view": "b"}, "class": 3}]}
    c = PlainAnnotator().next(_fake_ann(["a"], lifted), truth, lab)
    assert (c.cls, c.positive, c.x, c.y) == (5, True, 4.5, 4.5)
    own = {"a": [{"id": "p1", "x": 1.5, "y": 1.5, "positive": True, "class": 3}]}
    c = PlainAnnotator().next(_fake_ann(["a"], own), truth, lab)
    assert (c.cls, c.positive) == (3, False)


def test_plain_run_never_undoes(models, tmp_path):
    """Through the real tool: the plain annotator's curve is the score after every click (no
    undo), and a run stops at the cap."""
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False, resume=False)
    truth = toy_truth(ann)
    run = simulate_session(ann, truth, target=1.01, cap=4, annotator="plain")
    assert len(run.clicks) == 4 and not any(c.undone for c in run.clicks)
    assert run.curve[-1] == pytest.approx(miou_by_hand(truth.gt, {v: ann.labels(v) for v in ann.views}))


def test_classes_under_min_class_px_are_not_scored():
    """Two views, 10×10: class 5 everywhere but a 2-px class 7 in view a and a 3-px class 7 in
    view b (5 px pooled). The map calls all of it 5: by hand, IoU(5) = 195/200 and IoU(7) = 0,
    so the mIoU is 0.4875 with every class scored; with min_class_px 6 class 7 is unscored
    (its 5 px leave the valid set) and the mIoU is IoU(5) = 195/195 = 1; with 5, it stays."""
    gt = {v: np.full((10, 10), 5, np.uint8) for v in ("a", "b")}
    gt["a"][0, :2] = 7
    gt["b"][9, 7:] = 7
    maps = {v: np.full((10, 10), 5, np.uint8) for v in gt}
    alpha = {v: np.ones((10, 10), bool) for v in gt}
    assert miou(confusion(Truth.from_maps(gt, alpha), maps)) == pytest.approx(0.4875)
    assert miou(confusion(Truth.from_maps(gt, alpha, min_class_px=5), maps)) == pytest.approx(0.4875)
    t = Truth.from_maps(gt, alpha, min_class_px=6)
    assert int(sum(v.sum() for v in t.valid.values())) == 195
    assert miou(confusion(t, maps)) == pytest.approx(1.0)
