"""Which object a pixel shows where two objects' masks overlap (annotate/state/overlap.py),
against distances worked out by hand on a 1×10 strip."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.engines import OnnxSamEngine  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from annotate.state import overlap  # noqa: E402
from annotate.state.compose import Crop  # noqa: E402
from hcdata.classes import CLASS_ID  # noqa: E402


def strip_mask(c0: int, c1: int) -> Crop:
    m = np.zeros((1, 10), bool)
    m[0, c0:c1 + 1] = True
    return Crop(m)


def painted(objects) -> list[int]:
    lab = np.zeros((1, 10), np.uint8)
    overlap.paint_objects(lab, [(cls, strip_mask(*cols), np.array(pts, float).reshape(-1, 2))
                                for cls, cols, pts in objects])
    return lab[0].tolist()


def test_the_nearer_click_wins_the_overlap():
    """A (class 1, cols 0-6, clicked at x 1.5) then B (class 2, cols 3-9, clicked at x 8.5).
    Pixel centres c + 0.5; in the overlap (cols 3-6) A is 2, 3, 4, 5 away and B 5, 4, 3, 2:
    A keeps cols 3-4, B takes 5-6. Before (a later object wins), B had all of 3-6."""
    objs = [(1, (0, 6), [(1.5, 0.5)]), (2, (3, 9), [(8.5, 0.5)])]
    assert painted(objs) == [1, 1, 1, 1, 1, 2, 2, 2, 2, 2]
    overlap.NEAREST = False
    try:
        assert painted(objs) == [1, 1, 1, 2, 2, 2, 2, 2, 2, 2]
    finally:
        overlap.NEAREST = True


def test_a_tie_goes_to_the_later_object():
    """B clicked at x 7.5: col 4 (centre 4.5) is 3 from both clicks, so B (the later) takes it;
    col 3 is 2 from A and 4 from B."""
    assert painted([(1, (0, 6), [(1.5, 0.5)]), (2, (3, 9), [(7.5, 0.5)])]) == [1, 1, 1, 1, 2, 2, 2, 2, 2, 2]


@pytest.mark.parametrize("first, second, expect", [
    ([], [(8.5, 0.5)], [1, 1, 1, 2, 2, 2, 2, 2, 2, 2]),  # a clicked object over a lifted one
    ([(1.5, 0.5)], [], [1, 1, 1, 1, 1, 1, 1, 2, 2, 2]),  # a lifted object over a clicked one
    ([], [], [1, 1, 1, 2, 2, 2, 2, 2, 2, 2]),  # two lifted: the later, as before
])
def test_an_object_without_own_clicks_is_infinitely_far(first, second, expect):
    assert painted([(1, (0, 6), first), (2, (3, 9), second)]) == expect


def test_the_nearest_of_several_clicks_counts_and_three_objects_compose():
    """A (cols 0-9, clicks at x 0.5 and 9.5: every pixel within 4.5 of one), then B (cols 2-7,
    click at x 4.5: 2, 1, 0, 1, 2, 3 from cols 2-7), then C (cols 6-7, click at x 6.5). Cols 2-7
    to A: 2, 3, 4, 4, 3, 2 -> B wins 3-6 (1 <= 3, 0 <= 4, 1 <= 4, 2 <= 3); col 2 (2 vs 2) a tie,
    B; col 7 (3 vs 2) A. C over B at col 6 (0 vs 2) and over A at col 7 (1 vs 2): C takes both."""
    objs = [(1, (0, 9), [(0.5, 0.5), (9.5, 0.5)]), (2, (2, 7), [(4.5, 0.5)]), (3, (6, 7), [(6.5, 0.5)])]
    assert painted(objs) == [1, 1, 2, 2, 2, 2, 3, 3, 1, 1]


def test_through_the_session_the_overlap_is_split_at_the_bisector(tmp_path):
    """The toy scan with the tiny disc decoder, pre-labels off, nothing carried: a Torso click
    and then a Hair click 6 px to its right give two overlapping discs. In the label map each
    pixel of the overlap shows the object whose click is nearer (a tie: the later one, Hair),
    recomputed here from the two masks and the two points; the pixels of one mask only keep
    their class."""
    scan = F.make_toy_scan(tmp_path / "renders")
    ann = Annotation(scan, OnnxSamEngine(*F.export_tiny_sam(tmp_path / "m")), autosave=False,
                     resume=False, prior=False)
    v, hair, torso = "full_000", CLASS_ID["Hair"], F.TORSO
    p1, p2 = (44.5, 60.5), (50.5, 60.5)
    ann.click(v, *p1, True, torso, propagate=False)
    ann.click(v, *p2, True, hair, propagate=False)
    (_k1, c1, m1, _i, _n), (_k2, c2, m2, _i2, _n2) = ann.masks(v)
    assert (c1, c2) == (torso, hair)
    both = m1 & m2
    assert both.sum() > 10  # the discs overlap
    yy, xx = np.mgrid[0:m1.shape[0], 0:m1.shape[1]] + 0.5
    d1 = (xx - p1[0]) ** 2 + (yy - p1[1]) ** 2
    d2 = (xx - p2[0]) ** 2 + (yy - p2[1]) ** 2
    lab = ann.labels(v)
    assert (lab[both & (d2 <= d1)] == hair).all()
    assert (lab[both & (d2 > d1)] == torso).all()
    assert (lab[m1 & ~m2] == torso).all() and (lab[m2 & ~m1] == hair).all()
    assert (lab[both] == torso).any()  # before, the later object (Hair) had the whole overlap
