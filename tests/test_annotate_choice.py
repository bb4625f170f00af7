"""Candidate choice by class meaning (annotate/engines/choice.py) and the background encoder's
order (current view, then the nearest)."""
from __future__ import annotations

import numpy as np
import pytest

from annotate.engines import Prediction
from annotate.engines.choice import candidate_scores, choose
from hcdata.classes import CLASS_ID

H = W = 64


def person():
    a = np.zeros((H, W), bool)
    a[4:60, 20:44] = True  # the silhouette
    return a


def pred_of(masks, scores, best):
    return Prediction(np.stack(masks), np.asarray(scores, np.float32),
                      np.zeros((len(masks), 256, 256), np.float32), best)


def test_whole_person_candidate_is_not_a_jacket():
    a = person()
    jacket = np.zeros_like(a)
    jacket[14:34, 20:44] = True  # 20/56 of the person: 0.36 of the silhouette
    part = np.zeros_like(a)
    part[20:26, 28:34] = True  # a pocket
    # SAM's order: 0 single-mask output, 1-3 multimask; it ranks the whole person best
    p = pred_of([jacket, part, jacket, a], [0.9, 0.80, 0.90, 0.95], best=3)
    assert choose(p, CLASS_ID["Upper_Clothing"], a) == 2
    # the size rule is per class: Apparel may cover most of the person
    big = a.copy()
    big[50:60] = False  # 0.82 of the silhouette
    p = pred_of([jacket, part, jacket, big], [0.9, 0.80, 0.90, 0.95], best=3)
    assert choose(p, CLASS_ID["Apparel"], a) == 3


def test_prelabel_region_decides_between_nested_candidates():
    a = person()
    hair = np.zeros_like(a)
    hair[4:10, 24:40] = True
    head = np.zeros_like(a)
    head[4:16, 24:40] = True  # hair + face
    pre = np.full((H, W), 255, np.uint8)
    pre[4:10, 24:40] = CLASS_ID["Hair"]
    pre[10:16, 24:40] = CLASS_ID["Face_Neck"]
    p = pred_of([head, hair, head, a], [0.9, 0.85, 0.93, 0.97], best=3)
    # without pre-labels: the whole person is out (size), SAM's IoU picks among the rest
    assert choose(p, CLASS_ID["Hair"], a) == 2
    assert choose(p, CLASS_ID["Hair"], a, pre) == 1  # the hair alone, despite its lower IoU score
    # without pre-labels the size rule alone keeps the whole person out; SAM's IoU decides the rest
    assert choose(p, CLASS_ID["Face_Neck"], a) == 2
    s = candidate_scores(p.mask, p.scores, CLASS_ID["Hair"], a, pre)
    assert s[1] > s[2] > s[3]


def test_several_points_keep_the_single_mask_output_and_classical_is_untouched():
    a = person()
    m = np.zeros_like(a)
    m[10:20, 25:35] = True
    p = pred_of([m, m, m, a], [0.5, 0.6, 0.7, 0.99], best=0)
    assert choose(p, CLASS_ID["Hair"], a) == 0
    c = Prediction(np.stack([m, a, a]), np.zeros(3), np.zeros((3, 256, 256), np.float32), 0)
    assert choose(c, CLASS_ID["Hair"], a) == 0  # classical: no scores, its own pick


def test_session_uses_the_choice_and_cycle_still_cycles(tmp_path):
    """A SAM-format model whose best-IoU candidate is the whole scan: the session shows the
    class's candidate instead, and M still reaches every candidate."""
    import _annot_fixtures as F
    from annotate.engines import OnnxSamEngine
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / "r", size=96, azimuths=(0, 90))
    enc, dec = F.export_tiny_sam(tmp_path / "m")
    ann = Annotation(scan, OnnxSamEngine(enc, dec), views=["full_000", "full_090"], autosave=False)
    ann.click("full_000", 48.5, 60.5, True, "Left_Hand", propagate=False)
    (_k, _c, _m, idx, n), = ann.masks("full_000")
    ent = ann.object_masks("full_000", "5:0", dict(ann.objects("full_000"))["5:0"], None)
    seen = {idx}
    for _ in range(n - 1):
        seen.add(ann.cycle_mask("full_000", "Left_Hand"))
    assert seen == set(range(n)) and ent.n == n


def test_background_encoder_takes_the_viewed_view_then_its_neighbours(tmp_path):
    import _annot_fixtures as F
    from annotate.engines import ClassicalEngine
    from annotate.session import Annotation

    scan = F.make_toy_scan(tmp_path / "r", size=32, azimuths=(0, 45, 90, 180, 270))
    ann = Annotation(scan, ClassicalEngine(), views="all", autosave=False)
    assert ann.encode_order(None)[0] == ann.views[0]
    order = ann.encode_order("full_180")
    assert order[0] == "full_180" and order[-1] == "full_000"  # the opposite view last
    assert set(order[1:3]) == {"full_090", "full_270"}
    ann.focus("full_270")
    ann.encode_all()
    assert ann.progress["ready"] == ann.views and ann.progress["encoding"] is None
    assert all(ann.encoded(v) for v in ann.views)


@pytest.mark.parametrize("carry", ["lift", "points"])
def test_click_without_flags_does_what_the_ui_does(tmp_path, monkeypatch, carry):
    import _annot_fixtures as F
    from annotate.web import api
    from annotate.state import prompts
    from annotate import session
    from annotate.engines import ClassicalEngine
    from annotate.session import Annotation

    monkeypatch.setattr(prompts, "DEFAULT_CARRY", carry)
    monkeypatch.setattr(session, "DEFAULT_CARRY", carry)
    monkeypatch.setattr(api, "DEFAULT_CARRY", carry)
    scan = F.make_toy_scan(tmp_path / "r", size=64, azimuths=(0, 45))
    ann = Annotation(scan, ClassicalEngine(), views=["full_000", "full_045"], autosave=False)
    assert api.session_info(ann)["defaults"] == {"carry": carry}
    out = ann.click("full_000", 32.5, 36.5, True, "Torso")
    assert out["propagated"], out
    assert all(("lift" in q) == (carry == "lift") for q in out["propagated"])
    assert not ann.click("full_000", 30.5, 36.5, True, "Torso", propagate=False)["propagated"]


def test_done_view_fills_the_others_and_undo_takes_it_back(tmp_path):
    import _annot_fixtures as F
    from annotate.engines import ClassicalEngine
    from annotate.session import Annotation
    from hcdata.classes import IGNORE

    scan = F.make_toy_scan(tmp_path / "r", size=64, azimuths=(0, 45, 180))
    ann = Annotation(scan, ClassicalEngine(), views=["full_000", "full_045", "full_180"],
                     autosave=False, prior=False)
    ann.click("full_000", 32.5, 36.5, True, "Torso", propagate=False)
    before = ann.labels("full_045").copy()
    assert not (before == CLASS_ID["Torso"]).any()
    ann.set_done("full_000", True)
    assert ann.prompts()["views"]["full_045"]["prior_from"] == ["full_000"]
    after = ann.labels("full_045")
    # the torso the front labelled shows up in the 45° view, where that view saw nothing labelled
    assert (after == CLASS_ID["Torso"]).sum() > 50 and (before[after == CLASS_ID["Torso"]] == IGNORE).all()
    ann.undo("full_000")
    assert ann.prompts()["views"]["full_045"]["prior_from"] == [] and not ann.is_done("full_000")
    ann.redo("full_000")
    ann.set_done("full_000", False)  # reopened: no longer a source
    assert ann.prompts()["views"]["full_045"]["prior_from"] == []
    ann.set_done("full_000", True, fill=False)
    assert ann.prompts()["views"]["full_045"]["prior_from"] == []


def test_a_click_outside_its_class_grows_it_into_the_class_it_clicked_on():
    """Pre-labels: Lower_Clothing columns 0-3, Upper_Clothing 4-6, Left_Hand 7-9 of a 10×10
    person; a Lower_Clothing click at (row 5, col 5), on the Upper_Clothing the pre-labels show
    there. Candidate A: columns 4-6 (all its new pixels taken from Upper_Clothing, the class
    clicked on); B: the whole person (iou_pred 0.9, new pixels columns 4-9, half of them the
    hand's). By hand, growing: A = 0.8; B = 0.9 - 2·(1.0 - 0.6) - 30/60 = -0.4. The rule for
    a click inside its region would pick B: A = 0.8 - (30/30 - 0) = -0.2, B = 0.9 - 0.8 + 40/100
    - (60/100 - 40/100) = 0.3."""
    a = np.ones((10, 10), bool)
    lower, upper, hand = CLASS_ID["Lower_Clothing"], CLASS_ID["Upper_Clothing"], CLASS_ID["Left_Hand"]
    pre = np.zeros((10, 10), np.uint8)
    pre[:, :4], pre[:, 4:7], pre[:, 7:] = lower, upper, hand
    A = np.zeros_like(a)
    A[:, 4:7] = True
    s = candidate_scores([A, a], np.array([0.8, 0.9]), lower, a, pre, at=(5, 5))
    assert np.allclose(s, [0.8, -0.4])
    s_inside = candidate_scores([A, a], np.array([0.8, 0.9]), lower, a, pre)
    assert np.allclose(s_inside, [-0.2, 0.3])
    p = pred_of([a, A, a, a], [0.9, 0.8, 0.9, 0.9], best=2)
    assert choose(p, lower, a, pre, at=(5, 5)) == 1
    assert choose(p, lower, a, pre) == 2
    # a candidate that misses the clicked pixel is never the answer to it
    B = np.zeros_like(a)
    B[:, 8:] = True
    s = candidate_scores([B, A], np.array([0.99, 0.5]), lower, a, pre, at=(5, 5))
    assert s[1] > s[0]
