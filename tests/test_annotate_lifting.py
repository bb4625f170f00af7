"""Masks and strokes lifted through the scan surface (issue 10 part 3), checked against the toy
scene's analytic geometry (ray-cast spheres), not against the warping code."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.views import surface  # noqa: E402
from annotate.engines import ClassicalEngine, OnnxSamEngine, resized_shape  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from hcdata.classes import CLASS_ID  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402

SIZE = 96


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


@pytest.fixture()
def toy(tmp_path):
    return F.make_toy_scan(tmp_path / "renders", size=SIZE)


def world_of(scan, view, x, y):
    """The toy surface point under a pixel, from the ray-cast (independent of the warp code)."""
    meta = json.loads((scan / "meta.json").read_text())
    cam = next(c for c in meta["cameras"] if c["name"] == view)
    K, w2c = np.array(cam["K"]), np.array(cam["w2c"])
    depth, _parts, _rgb = F.raycast(K, w2c, SIZE)
    z = depth[int(y), int(x)]
    assert z > 0
    ray = np.linalg.inv(K) @ np.array([x, y, 1.0]) * z
    R, t = w2c[:3, :3], w2c[:3, 3]
    return R.T @ (ray - t)


def test_propagate_mask_points_land_on_the_source_mask(toy):
    """A mask on the right side of the torso in the front view: the side view that sees that
    surface gets prompt points on it, the back view gets nothing."""
    scan = load_scan(toy)
    _d, parts, _rgb = F.raycast(scan.camera("full_000").K, scan.camera("full_000").w2c, SIZE)
    _yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    mask = (parts == F.TORSO) & (xx > 58)  # the torso's +X side, as full_090 sees it
    out = surface.propagate_mask(scan, "full_000", mask)
    assert set(out) == {"full_090", "full_180", "full_270"}
    assert out["full_180"].empty and out["full_270"].empty
    side = out["full_090"]
    assert len(side.points) >= 1 and side.mask.sum() > 30
    for x, y in side.points:
        X = world_of(toy, "full_090", x, y)
        u, v = F.project_world(toy, "full_000", X)
        assert mask[int(v), int(u)], (x, y, u, v)
        assert side.mask[int(y), int(x)]
    # Every projected pixel is a surface point the source sees, inside its mask (analytic).
    cam = scan.camera("full_000")
    src_depth, _p, _r = F.raycast(cam.K, cam.w2c, SIZE)
    ys, xs = np.nonzero(side.mask)
    for y, x in zip(ys, xs):
        X = world_of(toy, "full_090", x + 0.5, y + 0.5)
        u, v = F.project_world(toy, "full_000", X)
        z = (cam.w2c[:3, :3] @ X + cam.w2c[:3, 3])[2]
        sl = np.s_[max(int(v) - 1, 0):int(v) + 2, max(int(u) - 1, 0):int(u) + 2]
        assert mask[sl].any(), (x, y)
        assert np.abs(src_depth[sl] - z).min() < 0.03, (x, y, "not visible in the source")


def test_sample_points_interior_most():
    m = np.zeros((40, 60), bool)
    m[10:30, 5:15] = True  # 20×10 bar: its interior-most pixels are the middle column band
    m[5:35, 30:58] = True  # 30×28 block: larger, so it goes first
    pts = surface.sample_points(m, n=2)
    assert len(pts) == 2
    (x0, y0), (x1, y1) = pts
    assert 42 <= x0 <= 46 and 18 <= y0 <= 22  # the block's centre
    assert 9 <= x1 <= 11 and 13 <= y1 <= 27  # then the bar's middle
    assert surface.sample_points(np.zeros((5, 5), bool)).shape == (0, 2)


def test_mask_input_logits_in_sams_frame():
    """SAM's 256² mask prompt covers the 1024 frame of the image resized by its long side and
    padded: cell (i, j) has its centre at (4j + 2, 4i + 2) there, i.e. at image pixel
    ((4j + 2)·w/rw, (4i + 2)·h/rh); padding cells are -10."""
    h, w = 64, 96
    mask = np.zeros((h, w), bool)
    mask[:, :48] = True  # left half
    seen = np.ones((h, w), bool)
    seen[:, 80:] = False
    lo = surface.mask_input_logits(mask, seen, "sam")
    rh, rw = resized_shape(h, w)
    assert (rh, rw) == (683, 1024)
    # by hand: cell j = 100 -> 1024-frame x 402 -> image x 402·96/1024 = 37.7 (left half)
    assert lo[10, 100] == 10.0
    assert lo[10, 130] == -10.0  # x = 522·96/1024 = 48.9: right half, seen
    assert lo[10, 230] == 0.0  # x = 922·96/1024 = 86.4: not seen by the source
    assert lo[200, 100] == -10.0  # y = 802 > 683: padding
    assert surface.mask_input_logits(mask, seen, "classical") is None


def test_lifted_mask_follows_its_source(models, toy):
    """A click in one view, lifted: the side view's label map gets the class on the shared
    surface (with the projected mask as the mask prompt), the back view nothing; a further click
    in the source changes the target too; done views are left alone; replay is identical."""
    eng = OnnxSamEngine(*models)
    ann = Annotation(toy, eng, autosave=False, prior=False)
    ann.set_done("full_270", True)
    out = ann.click("full_000", 62.5, 60.5, True, "Upper_Clothing", lift=True)
    assert {p["view"] for p in out["propagated"]} == {"full_090", "full_180"}
    assert ann.prompts()["views"]["full_270"]["points"] == []
    src = ann.masks("full_000")[0][2]
    side = ann.labels("full_090") == CLASS_ID["Upper_Clothing"]
    assert side.sum() > 20 and not (ann.labels("full_180") == CLASS_ID["Upper_Clothing"]).any()
    # The target's mask came with the lifted mask prompt (the tiny decoder ignores it, but the
    # engine got it): rerun the prompt by hand.
    el = ann.chain_of("full_090", dict(ann.objects("full_090"))["22:0"])[0]
    lp = ann.lift_prompt("full_090", el)
    assert lp.mask_input is not None and lp.mask_input.shape == (256, 256) and (lp.mask_input > 0).any()
    assert len(lp.points) == 1 and lp.box is not None  # SAM: one point, the box, the mask
    expect = eng.predict(ann.embedding("full_090"), lp.points, lp.labels, lp.mask_input,
                         ann.pixels("full_090")["alpha"], box=lp.box)
    np.testing.assert_array_equal(side, expect.mask(expect.best))
    # The source grows: the target follows.
    ann.click("full_000", 66.5, 52.5, True, "Upper_Clothing", propagate=False)
    assert not np.array_equal(ann.masks("full_000")[0][2], src)
    side2 = ann.labels("full_090") == CLASS_ID["Upper_Clothing"]
    assert not np.array_equal(side2, side)
    fresh = Annotation(F.make_toy_scan(toy.parent.parent / "r2", size=SIZE), OnnxSamEngine(*models),
                       autosave=False, prior=False, resume=False)
    fresh.load_prompts(json.loads(json.dumps(ann.prompts())))
    for v in ann.views:
        np.testing.assert_array_equal(fresh.labels(v), ann.labels(v))


def test_lifted_brush_stroke_paints_the_same_surface(toy):
    ann = Annotation(toy, ClassicalEngine(), autosave=False, prior=False)
    ann.stroke("full_000", "Apparel", 3, [[64.0, 50.0], [70.0, 62.0]], lift=True)
    painted0 = ann.labels("full_000") == CLASS_ID["Apparel"]
    side = ann.labels("full_090") == CLASS_ID["Apparel"]
    assert side.sum() > 5
    for y, x in zip(*np.nonzero(side)):
        u, v = F.project_world(toy, "full_000", world_of(toy, "full_090", x + 0.5, y + 0.5))
        assert painted0[max(int(v) - 1, 0):int(v) + 2, max(int(u) - 1, 0):int(u) + 2].any()
    assert not (ann.labels("full_180") == CLASS_ID["Apparel"]).any()
    ann.undo("full_000")  # one edit: the stroke and its lifted copies
    assert not (ann.labels("full_090") == CLASS_ID["Apparel"]).any()


def test_lifted_mask_keeps_sams_answer_only_where_it_agrees_with_the_projection():
    """SAM's answer to a lifted prompt against the projected mask: kept at IoU >= LIFT_AGREE,
    else the projection is the mask (a foot lifted into a view where SAM answers with the shoe);
    the projection is one more candidate either way, with the lifted mask prompt as its logits."""
    from annotate.engines import Prediction
    from annotate.state.compose import LIFT_AGREE, with_projection

    region = np.ones((20, 20), bool)
    proj = np.zeros((20, 20), bool)
    proj[5:15, 5:15] = True  # 100 px
    lp = surface.MaskPrompt(np.array([[10.5, 10.5]]), np.ones(1, np.float32), proj, region,
                            np.full((256, 256), 7.0, np.float32))

    def pred_with(mask):
        return Prediction([np.zeros_like(mask), mask], [0.1, 0.9], np.zeros((2, 256, 256), np.float32), 1)

    close = proj.copy()
    close[5:15, 15:17] = True  # IoU 100/120
    shoe = np.zeros((20, 20), bool)
    shoe[0:20, 0:10] = True  # IoU 50/250 with the projection
    assert 100 / 120 >= LIFT_AGREE > 50 / 250
    kept = with_projection(pred_with(close), lp, region)
    assert kept.best == 1 and kept.n == 3 and np.array_equal(kept.mask(2), proj)
    swapped = with_projection(pred_with(shoe), lp, region)
    assert swapped.best == 2 and np.array_equal(swapped.mask(swapped.best), proj)
    assert (swapped.low_res[2] == 7.0).all()  # a click there continues from the lifted prompt


def test_a_cached_lifted_prompt_gives_back_the_same_prompt():
    """The session keeps lifted prompts compact (mask cropped, logits as signs): what it gives
    back equals prompt_from_projection's mask, points, box and logits exactly."""
    from annotate.views.lifting import _StoredPrompt

    rng = np.random.default_rng(2)
    proj = np.zeros((96, 96), bool)
    proj[30:60, 20:45] = rng.random((30, 25)) > 0.2
    seen = proj | (rng.random((96, 96)) > 0.5)
    lp = surface.prompt_from_projection(proj, seen, "sam")
    back = _StoredPrompt(lp).prompt()
    np.testing.assert_array_equal(back.mask, lp.mask)
    np.testing.assert_array_equal(back.mask_input, lp.mask_input)
    np.testing.assert_array_equal(back.points, lp.points)
    np.testing.assert_array_equal(back.box, lp.box)
    assert back.mask_input.dtype == np.float32
    odd = surface.MaskPrompt(lp.points, lp.labels, lp.mask, seen, lp.mask_input * 0.5, lp.box)
    with pytest.raises(ValueError, match="logits"):
        _StoredPrompt(odd)


def test_a_stroke_without_flags_does_what_the_ui_does(toy):
    """One default: Annotation.stroke without ``lift`` lifts when prompts.DEFAULT_CARRY is
    "lift" (the page's box starts ticked from it), like click."""
    from annotate.state.prompts import DEFAULT_CARRY

    ann = Annotation(toy, ClassicalEngine(), autosave=False, prior=False)
    ann.stroke("full_000", "Hair", 3, [[40, 20], [50, 20]])
    lifted = [v for v in ann.views if v != "full_000"
              and any("lift" in s for s in ann.prompts()["views"][v]["strokes"])]
    assert lifted == ([v for v in ann.views if v != "full_000"] if DEFAULT_CARRY == "lift" else [])
    ann.stroke("full_000", "Hair", 3, [[40, 30], [50, 30]], lift=False)
    assert sum(len(ann.prompts()["views"][v]["strokes"]) for v in ann.views) == 2 + len(lifted)
