"""The simulated annotator (annotate/simulate.py) against positions computed by hand.

Toy masks whose distance-transform maxima are known in closed form: a (2r+1)² square's unique
interior-most pixel is its centre, at distance r + 1 from the nearest pixel outside it (the
padded border counts as outside). Engines are fakes whose masks are fixed functions of the
number of clicks, so the stop rule and the signs are checked exactly.
"""
from __future__ import annotations

import types

import numpy as np
import pytest

from annotate.engines import Embedding, OnnxSamEngine, Prediction
from annotate.simulate import (
    ClassPrompt,
    Click,
    interior_points,
    iou,
    next_click,
    simulate_view,
)


def square(shape, y0, x0, side):
    m = np.zeros(shape, bool)
    m[y0:y0 + side, x0:x0 + side] = True
    return m


def test_click_at_centre_of_missed_square_is_positive():
    gt = square((10, 12), 1, 2, 7)  # rows 1..7, cols 2..8: centre (5, 4)
    c = next_click(np.zeros_like(gt), gt)
    assert (c.x, c.y, c.positive) == (5.5, 4.5, True)


def test_image_border_counts_as_boundary():
    # A 5×5 square in the corner: with the padding its centre (2, 2) is interior-most; without
    # it the border would look like more surface and the click would slide to the corner.
    gt = square((12, 12), 0, 0, 5)
    c = next_click(np.zeros_like(gt), gt)
    assert (c.x, c.y) == (2.5, 2.5)


def test_false_positive_region_gets_negative_click():
    gt = square((20, 20), 2, 2, 3)  # 3×3 object
    pred = square((20, 20), 10, 10, 5)  # a 5×5 false positive, no overlap: largest error
    c = next_click(pred, gt)
    assert (c.x, c.y, c.positive) == (12.5, 12.5, False)


def test_largest_region_wins_over_deepest_point():
    # A 1×30 miss (area 30, depth 1) beside a 4×4 miss (area 16, depth 2): the protocol goes to
    # the largest region, i.e. the line, at its first (leftmost) pixel: every pixel ties at 1.
    gt = np.zeros((20, 40), bool)
    gt[15, 5:35] = True
    gt[2:6, 2:6] = True
    c = next_click(np.zeros_like(gt), gt)
    assert (c.x, c.y, c.positive) == (5.5, 15.5, True)


def test_valid_mask_hides_pixels_and_no_error_means_no_click():
    gt = square((10, 10), 2, 2, 5)
    assert next_click(gt.copy(), gt) is None
    valid = ~square((10, 10), 0, 0, 10)
    assert next_click(np.zeros_like(gt), gt, valid) is None
    assert iou(np.zeros_like(gt), gt, valid) == 1.0
    assert iou(square((10, 10), 2, 2, 4), gt) == pytest.approx(16 / 25)


def test_interior_points_one_per_component_largest_first():
    m = square((30, 30), 1, 1, 5) | square((30, 30), 10, 10, 7)
    pts = interior_points(m, n=3)
    assert [(p.x, p.y) for p in pts] == [(13.5, 13.5), (3.5, 3.5)]
    assert interior_points(m, n=1)[0].x == 13.5


class RowsEngine:
    """Fake engine: each positive click reveals three more rows of the class's 9×9 square
    (rows from the top), a negative click has no effect. Records what it was asked."""

    family = "classical"

    def __init__(self, gt_square: np.ndarray, extra: np.ndarray | None = None):
        self.sq, self.extra, self.calls = gt_square, extra, []
        self.y0 = int(np.nonzero(gt_square.any(1))[0][0])

    def predict(self, emb, coords, labels, mask_input=None, region=None):
        self.calls.append((np.asarray(coords).copy(), np.asarray(labels).copy()))
        npos, nneg = int((labels > 0).sum()), int((labels == 0).sum())
        m = self.sq.copy()
        m[self.y0 + 3 * npos:] = False
        if self.extra is not None and nneg == 0:
            m |= self.extra  # over-segments until a negative click comes
        return Prediction(m[None], np.zeros(1), np.zeros((1, 256, 256), np.float32), 0)


def _view(shape=(16, 16)):
    sq = square(shape, 3, 4, 9)  # rows 3..11, cols 4..12
    gt = np.where(sq, 5, 3).astype(np.uint8)  # class 5 on the square, class 3 around it
    alpha = np.ones(shape, bool)
    start = np.where(sq, 255, 3).astype(np.uint8)  # class 3 already right, the square unlabelled
    emb = Embedding({}, shape, shape)
    return gt, sq, alpha, start, emb


def test_stop_rule_target_and_cap():
    gt, sq, alpha, start, emb = _view()
    # IoU after 1, 2, 3 clicks: 3/9, 6/9, 9/9.
    for target, cap, clicks, capped in ((0.6, 20, 2, []), (0.9, 20, 3, []), (0.9, 2, 2, [5])):
        eng = RowsEngine(sq)
        r = simulate_view(eng, emb, alpha, gt, start, target=target, cap=cap)
        assert r.clicks[5] == clicks and r.capped == capped
        assert r.iou[5] == pytest.approx(clicks * 3 / 9)
        assert r.clicks[3] == 0  # class 3 was right from the start
    # Where the clicks went: the whole square (centre (8, 7)), then rows 6..11 (6 rows × 9 cols:
    # depth 3 on rows 8 and 9, cols 6..10; first in row-major order: (6, 8)), then rows 9..11
    # (depth 2 on row 10, cols 5..11: (5, 10)).
    eng = RowsEngine(sq)
    simulate_view(eng, emb, alpha, gt, start, target=0.9)
    firsts = [c[-1] for c, _l in eng.calls]
    assert [tuple(f) for f in firsts] == [(8.5, 7.5), (6.5, 8.5), (5.5, 10.5)]
    # every call carries all of the class's clicks so far, all positive here
    assert [len(c) for c, _l in eng.calls] == [1, 2, 3]


def test_negative_click_on_leak_then_stop():
    gt, sq, alpha, start, emb = _view((20, 20))
    leak = square((20, 20), 14, 14, 5)  # 5×5 false positive under the square's class
    eng = RowsEngine(sq, extra=leak)
    seen = []
    r = simulate_view(eng, emb, alpha, gt, start, target=0.99,
                      on_click=lambda c, click, lab: seen.append((c, click.positive)))
    # 1st click: centre, +; now 3 rows (27 px) right and a 25 px leak vs 54 px missed rows:
    # positive again; ... the leak stays until it is the largest error region.
    signs = [s for _c, s in seen]
    assert signs[0] is True and False in signs
    k = signs.index(False)
    coords, labels = eng.calls[k]
    assert tuple(coords[-1]) == (16.5, 16.5) and labels[-1] == 0  # centre of the leak
    assert r.iou[5] == 1.0 and r.clicks[5] == 4  # 3 positives + 1 negative


def test_prompts_applied_before_clicks_and_cost_nothing():
    gt, sq, alpha, start, emb = _view()
    eng = RowsEngine(sq)
    # A propagated prompt with three positive points: the whole square before any click.
    prompt = ClassPrompt(points=[Click(8.5, 7.5, True)] * 3, apply=True)
    r = simulate_view(eng, emb, alpha, gt, start, {5: prompt}, target=0.99)
    assert r.clicks[5] == 0 and r.iou[5] == 1.0 and len(eng.calls) == 1


def test_mask_prompt_round_trips_through_sam_frame():
    from annotate.views.surface import mask_input_logits

    # mask -> 256² logits -> the engine's own low-res-to-image warp gives the mask back.
    h, w = 96, 128
    m = np.zeros((h, w), bool)
    m[20:70, 30:90] = True
    emb = Embedding({}, (h, w), (768, 1024))
    low = mask_input_logits(m, np.ones_like(m), "sam")
    back = OnnxSamEngine._low_res_to_image(types.SimpleNamespace(family="sam"), low, emb) > 0
    assert iou(back, m) > 0.97
    assert (low[192:] < 0).all()  # padding rows below the resized image stay background


def test_noc_at_lower_thresholds_from_one_click_sequence():
    gt, sq, alpha, start, emb = _view()
    # IoU 0, 1/3, 2/3, 1 after 0..3 clicks; a threshold never reached before the stop counts
    # the cap, a threshold reached before the first click counts 0.
    r = simulate_view(RowsEngine(sq), emb, alpha, gt, start, target=0.9,
                      thresholds=(0.3, 0.6, 0.9, 0.95))
    assert {t: r.reached[t][5] for t in (0.3, 0.6, 0.9, 0.95)} == {0.3: 1, 0.6: 2, 0.9: 3, 0.95: 3}
    assert r.reached[0.3][3] == 0
    r = simulate_view(RowsEngine(sq), emb, alpha, gt, start, target=0.9, cap=2, thresholds=(0.6, 0.9))
    assert r.reached[0.6][5] == 2 and r.reached[0.9][5] == 2 and r.capped == [5]


def _brute_force_click(pred, gt):
    """Independent reference: components by flood fill, exact Euclidean distance from each pixel
    centre to the nearest pixel outside the region (the one-pixel ring around the image
    included), first maximum in row-major order."""
    h, w = gt.shape
    best = None
    for positive, err in ((True, gt & ~pred), (False, pred & ~gt)):
        seen = np.zeros_like(err)
        for y0, x0 in zip(*np.nonzero(err)):
            if seen[y0, x0]:
                continue
            comp, stack = [], [(y0, x0)]
            seen[y0, x0] = True
            while stack:
                y, x = stack.pop()
                comp.append((y, x))
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        yy, xx = y + dy, x + dx
                        if 0 <= yy < h and 0 <= xx < w and err[yy, xx] and not seen[yy, xx]:
                            seen[yy, xx] = True
                            stack.append((yy, xx))
            if best is None or len(comp) > len(best[0]):
                best = (comp, positive)
    comp, positive = best
    region = np.zeros((h + 2, w + 2), bool)
    for y, x in comp:
        region[y + 1, x + 1] = True
    oy, ox = np.nonzero(~region)
    dist = {(y, x): np.sqrt(((oy - y - 1) ** 2 + (ox - x - 1) ** 2).min()) for y, x in comp}
    top = max(dist.values())
    y, x = min(p for p, d in dist.items() if d == top)
    return x + 0.5, y + 0.5, positive


def test_next_click_matches_brute_force_on_random_blobs():
    import cv2

    rng = np.random.default_rng(3)
    for _ in range(25):
        # smooth random blobs: irregular outlines where Euclidean and city-block maxima differ
        a = cv2.GaussianBlur(rng.random((24, 28)).astype(np.float32), (0, 0), 2.5)
        b = cv2.GaussianBlur(rng.random((24, 28)).astype(np.float32), (0, 0), 2.5)
        gt, pred = a > np.quantile(a, 0.55), b > np.quantile(b, 0.6)
        c = next_click(pred, gt)
        assert (c.x, c.y, c.positive) == _brute_force_click(pred, gt)


class RegionEngine:
    """Fake engine: the mask is the union of the regions that contain a positive point."""

    family = "classical"

    def __init__(self, regions: list[tuple[np.ndarray, np.ndarray]]):
        self.regions = regions  # (where a point lands, the mask it gives)

    def predict(self, emb, coords, labels, mask_input=None, region=None):
        m = np.zeros(self.regions[0][0].shape, bool)
        for (x, y), lb in zip(coords, labels):
            for where, mask in self.regions:
                if lb > 0 and where[int(y), int(x)]:
                    m |= mask
        return Prediction(m[None], np.zeros(1), np.zeros((1, 256, 256), np.float32), 0)


def test_the_class_just_clicked_is_on_top():
    shape = (20, 20)
    sq, extra = square(shape, 2, 2, 8), square(shape, 14, 14, 4)
    gt = np.where(sq, 5, np.where(extra, 7, 3)).astype(np.uint8)
    start = np.where(sq | extra, 255, 3).astype(np.uint8)
    # Both classes come with propagated prompts; class 7's (applied later, so above) leaks over
    # class 5's square; class 5's click must bring its mask back on top.
    eng = RegionEngine([(sq, sq), (extra, sq | extra)])
    prompts = {5: ClassPrompt(points=[Click(5.5, 5.5, True)], apply=True),
               7: ClassPrompt(points=[Click(15.5, 15.5, True)], apply=True)}
    r = simulate_view(eng, Embedding({}, shape, shape), np.ones(shape, bool), gt, start, prompts,
                      target=0.9)
    assert r.clicks == {3: 0, 5: 1, 7: 0} and r.iou[5] == 1.0 and r.iou[7] == 1.0


def test_engine_failure_keeps_mask_and_counts_the_click():
    import cv2

    gt, sq, alpha, start, emb = _view()

    class Failing(RowsEngine):
        def predict(self, emb, coords, labels, mask_input=None, region=None):
            if len(coords) == 2:  # GrabCut's "no foreground samples" assertion
                raise cv2.error("initGMMs")
            return super().predict(emb, coords, labels, mask_input, region)

    r = simulate_view(Failing(sq), emb, alpha, gt, start, target=0.9)
    # click 1: 3 rows (IoU 1/3); click 2 raises (still 3 rows); click 3: all 9 rows
    assert r.engine_failures == 1 and r.clicks[5] == 3 and r.iou[5] == 1.0
