"""The labeller for a working day: determinism, bounded cost, names from data are data, box prompts,
per-view undo, locked done views, review data, a renders folder with several scans."""
from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.web.api import disagreement, unlabelled_regions  # noqa: E402
from annotate.engines import ClassicalEngine, OnnxSamEngine  # noqa: E402
from annotate.state.prompts import AnnotationError  # noqa: E402
from annotate.session import Annotation  # noqa: E402
from hcdata import format as fmt  # noqa: E402
from hcdata.classes import CLASS_ID, IGNORE  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return F.export_tiny_sam(tmp_path_factory.mktemp("m"))


def textured_image(h=256, seed=3):
    rng = np.random.default_rng(seed)
    low = rng.random((16, 16, 3)).astype(np.float32)
    img = (cv2.resize(low, (h, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
    img = (img.astype(int) + rng.integers(-25, 25, img.shape)).clip(0, 255).astype(np.uint8)
    region = np.zeros((h, h), np.uint8)
    cv2.circle(region, (h // 2, h // 2), int(h * 0.43), 1, -1)
    return img, region.astype(bool)


# ---------------------------------------------------------------- determinism
def test_classical_engine_is_a_pure_function():
    """Equal calls give equal masks whatever OpenCV's RNG went through before (GrabCut seeds
    its colour models from it)."""
    img, region = textured_image()
    eng = ClassicalEngine()
    emb = eng.encode(img)
    masks = []
    for seed in (1, 7920, 15839, 23758, 31677):
        cv2.setRNGSeed(seed)  # what earlier calls (or other code) left behind
        masks.append(eng.predict(emb, np.array([[128.5, 128.5], [60.5, 120.5]]), np.array([1, 1]),
                                 None, region).masks)
    for m in masks[1:]:
        np.testing.assert_array_equal(m, masks[0])


def _session_edits(ann):
    """A short session with everything that changes labels: propagated clicks, a negative
    click, a box, a mask choice, strokes (brush and eraser), undo/redo, previews in between."""
    ann.click("full_000", 48.5, 60.5, True, "Upper_Clothing")
    ann.preview("full_000", 30.5, 30.5, True, "Hair")
    ann.click("full_000", 40.5, 50.5, False, "Upper_Clothing")
    ann.click("full_090", 50.5, 30.5, True, "Hair")
    ann.click("full_180", 20.0, 20.0, True, "Apparel", box=[30.0, 40.0, 70.0, 80.0])
    ann.cycle_mask("full_000", "Upper_Clothing")
    ann.stroke("full_090", "Left_Hand", 3, [[40.2, 50.1], [45.3, 55.7]])
    ann.stroke("full_000", None, 4, [[48.0, 60.0]])
    ann.preview("full_270", 48.5, 40.5, True, "Torso")
    ann.click("full_270", 48.5, 40.5, True, "Torso")
    ann.undo("full_270")
    ann.redo("full_270")
    ann.click("full_000", 52.5, 70.5, True, "Upper_Clothing")
    ann.undo()


def test_labels_byte_identical_ui_restart_and_replay_in_other_processes(tmp_path):
    """The session's label PNGs == a restart's (no edits) == `--no-ui` replays in two fresh
    processes, byte for byte (classical engine on a textured toy scan)."""
    scan = F.make_toy_scan(tmp_path / "ui", textured=True)
    ann = Annotation(scan, ClassicalEngine())
    _session_edits(ann)
    ann.flush(all_views=True)
    ann.close()
    ui = {v: fmt.label_path(scan, v).read_bytes() for v in ann.views}
    prompts = scan / "annotation" / "prompts.json"

    again = Annotation(scan, ClassicalEngine())  # restart: resumes prompts.json
    again.flush(all_views=True)
    assert {v: fmt.label_path(scan, v).read_bytes() for v in again.views} == ui

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for k in range(2):
        other = F.make_toy_scan(tmp_path / f"replay{k}", textured=True)
        r = subprocess.run([sys.executable, "-m", "annotate", "--scan", "toy", "--renders",
                            str(other.parent), "--prompts", str(prompts), "--no-ui"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
        assert r.returncode == 0, r.stderr
        assert {v: fmt.label_path(other, v).read_bytes() for v in ann.views} == ui


# ---------------------------------------------------------------- bounded cost
def test_undo_entries_are_deltas_not_copies(models, tmp_path):
    """An edit's undo entry holds what it changed: its size does not grow with the session."""
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)

    def last_entry_size():
        return len(pickle.dumps(ann.history.done[-1]))

    ann.click("full_000", 40.5, 50.5, True, "Torso", propagate=False)
    small = last_entry_size()
    rng = np.random.default_rng(0)
    for i in range(300):
        v = ann.views[i % 4]
        ann.click(v, *(rng.uniform(20, 76, 2).round(1) + 0.5), True, i % 28, propagate=False)
    ann.click("full_000", 41.5, 50.5, True, "Torso", propagate=False)
    assert last_entry_size() <= small + 8  # ids grow by a digit or two, nothing else


def test_no_mask_recompute_for_untouched_objects(models, tmp_path):
    """28 classes × 4 views of objects: a new click decodes once (the 48-entry cache thrashed)."""
    eng = OnnxSamEngine(*models)
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), eng, autosave=False)
    for v in ann.views:
        for c in range(28):
            ann.click(v, 30.5 + c, 50.5, True, c, propagate=False)
        ann.labels(v)
    before = eng.decode_calls
    ann.click("full_090", 60.5, 40.5, True, 5, propagate=False)
    for v in ann.views:
        ann.labels(v)
    assert eng.decode_calls - before == 1


def test_prompts_saved_compact_valid_and_complete(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models))
    _session_edits(ann)
    text = (ann.prompts_path).read_text()
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in prompts.json")) == ann.prompts()
    # Stroke points are stored rounded to 1/100 px and deduplicated: what is drawn is what is saved.
    s = ann.stroke("full_180", 3, 2.5, [[10.123456, 10.0], [10.123, 10.0], [12.0, 11.0]])
    saved = json.loads(ann.prompts_path.read_text())["views"]["full_180"]["strokes"]
    assert next(st for st in saved if st["id"] == s)["points"] == [[10.12, 10.0], [12.0, 11.0]]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "x"])
def test_non_finite_numbers_refused(models, tmp_path, bad):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    with pytest.raises(AnnotationError):
        ann.click("full_000", bad, 10.5, True, "Torso")
    with pytest.raises(AnnotationError):
        ann.stroke("full_000", 3, 2, [[10.0, 10.0], [bad, 12.0]])
    with pytest.raises(AnnotationError):
        ann.stroke("full_000", 3, bad, [[10.0, 10.0]])
    with pytest.raises(AnnotationError):
        ann.load_prompts({"full_000": [{"x": bad, "y": 3, "class": 1}]})
    assert ann.history.count() == (0, 0)


def test_prompt_file_with_nan_is_one_clear_error(models, tmp_path):
    scan = F.make_toy_scan(tmp_path / "r")
    bad = tmp_path / "p.json"
    bad.write_text('{"full_000": [{"x": NaN, "y": 3, "class": 1}]}')
    r = subprocess.run([sys.executable, "-m", "annotate", "--scan", "toy", "--renders", str(scan.parent),
                        "--prompts", str(bad), "--no-ui"], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300, check=False)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(err) == 1 and str(bad) in err[0] and "NaN" in err[0], r.stderr


# ---------------------------------------------------------------- names from data
UNSAFE = ["a/../../../../victim/full_000", "<img src=x onerror=alert(1)>", ".hidden", "..", "",
          "a\\b", "x" * 200, "full 000"]


@pytest.mark.parametrize("name", UNSAFE)
def test_load_scan_refuses_unsafe_camera_names(tmp_path, name):
    scan = F.make_toy_scan(tmp_path / "r")
    meta = json.loads((scan / "meta.json").read_text())
    meta["cameras"][1]["name"] = name
    (scan / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(fmt.FormatError) as e:
        load_scan(scan)
    msg = str(e.value)
    assert "meta.json" in msg and "unsafe camera name" in msg and "\n" not in msg


@pytest.mark.parametrize("name", ["../victim", "<b>x</b>", ".x", 7])
def test_load_scan_refuses_unsafe_scan_ids(tmp_path, name):
    scan = F.make_toy_scan(tmp_path / "r")
    meta = json.loads((scan / "meta.json").read_text())
    meta["scan_id"] = name
    (scan / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(fmt.FormatError, match="unsafe scan_id"):
        load_scan(scan)


def test_auto_cannot_write_through_a_crafted_camera_name(tmp_path):
    scan = F.make_toy_scan(tmp_path / "renders")
    meta = json.loads((scan / "meta.json").read_text())
    old = meta["cameras"][0]["name"]
    meta["cameras"][0]["name"] = "a/../../../../victim/full_000"
    (scan / "meta.json").write_text(json.dumps(meta))
    for p in ("rgb", "alpha", "depth", "parts"):  # the crafted name's files exist, too
        target = scan / p / "a" / ".." / ".." / ".." / ".." / "victim"
        target.mkdir(parents=True, exist_ok=True)
        shutil.copy(scan / p / f"{old}.png", target / "full_000.png")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    r = subprocess.run([sys.executable, "-m", "annotate", "--scan", "toy", "--renders",
                        str(scan.parent), "--auto"], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300, check=False)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(err) == 1 and "meta.json" in err[0] and "unsafe camera name" in err[0], r.stderr
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing written anywhere


def test_prompt_ids_and_from_views_are_validated(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    with pytest.raises(AnnotationError, match="id"):
        ann.load_prompts({"full_000": [{"id": "<img src=x>", "x": 3, "y": 3, "class": 1}]})
    with pytest.raises(AnnotationError, match="unknown view"):
        ann.load_prompts({"full_000": [{"x": 3, "y": 3, "class": 1,
                                        "from": {"view": "<script>", "id": "p1"}}]})
    with pytest.raises(AnnotationError, match="not among the views"):
        ann.load_prompts({"<svg onload=alert(1)>": [{"x": 3, "y": 3, "class": 1}]})


def test_page_inserts_data_as_text_only():
    """No HTML sinks in the page's script, no inline script or style the CSP would have to allow."""
    js = "".join(p.read_text() for p in sorted((ROOT / "annotate" / "web" / "static").glob("*.js")))
    assert "function onDown" in js and "function setState" in js  # both scripts read
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(",
                 "new Function"):
        assert sink not in js, sink
    html = (ROOT / "annotate" / "web" / "static" / "index.html").read_text()
    assert not re.search(r"<script(?![^>]*\ssrc=)", html)
    assert not re.search(r"\son\w+\s*=|\sstyle\s*=", html)


# ---------------------------------------------------------------- prompts and views
def test_box_prompt_sam_corners(models, tmp_path):
    """A box goes to SAM as two corner points labelled 2 and 3 (no padding point)."""
    eng = OnnxSamEngine(*models)
    scan = F.make_toy_scan(tmp_path / "r", size=96)
    ann = Annotation(scan, eng, autosave=False, prior=False)
    box = [20.0, 30.0, 60.0, 70.0]
    emb = ann.embedding("full_000")
    pred = eng.predict(emb, np.zeros((0, 2)), np.zeros(0), box=np.array(box))
    assert F.iou(pred.mask(pred.best), F.expected_box(96, 96, box)) > 0.95
    ann.click("full_000", 0, 0, True, "Apparel", box=box)
    lab = ann.labels("full_000")
    inside = F.expected_box(96, 96, box) & ann.pixels("full_000")["alpha"]
    assert (lab[inside] == CLASS_ID["Apparel"]).mean() > 0.95
    assert not (lab[~F.expected_box(96, 96, [18, 28, 62, 72])] == CLASS_ID["Apparel"]).any()
    assert ann.prompts()["views"]["full_000"]["points"][0]["box"] == box


def test_classical_box_stays_in_box(tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), ClassicalEngine(), autosave=False)
    box = [30.0, 40.0, 66.0, 80.0]
    ann.click("full_000", 0, 0, True, "Apparel", box=box)
    m = ann.masks("full_000")[0][2]
    assert m.any() and not m[~F.expected_box(96, 96, [29, 39, 67, 81], "sam2")].any()


def test_preview_changes_nothing(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    ann.click("full_000", 40.5, 50.5, True, "Torso", propagate=False)
    before = ann.prompts(), ann.history.count(), ann.labels("full_000").copy()
    m = ann.preview("full_000", 60.5, 50.5, True, "Torso")
    assert m[50, 60] and m[50, 40]  # the object's mask grown by the hovered point
    assert (ann.prompts(), ann.history.count()) == before[:2]
    np.testing.assert_array_equal(ann.labels("full_000"), before[2])


def test_undo_is_per_view_and_reports_what_it_touched(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    out = ann.click("full_000", 62.5, 60.5, True, "Torso")  # right side of the torso: full_090 sees it
    assert out["propagated"]
    ann.click("full_090", 50.5, 60.5, True, "Hair", propagate=False)
    touched = ann.undo("full_000")
    assert set(touched) == {"full_000"} | {p["view"] for p in out["propagated"]}
    pts = ann.prompts()["views"]
    assert pts["full_000"]["points"] == []
    assert [p["class"] for p in pts["full_090"]["points"]] == [CLASS_ID["Hair"]]  # kept
    assert ann.undo("full_000") == []  # nothing else was made there
    assert ann.redo("full_000") == touched


def test_done_views_are_locked_against_propagation(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    free = set(ann.propagate_point("full_000", 62.5, 60.5))
    assert "full_090" in free
    ann.set_done("full_090", True)
    out = ann.click("full_000", 62.5, 60.5, True, "Torso", lift=False)
    assert {p["view"] for p in out["propagated"]} == free - {"full_090"}
    assert ann.prompts()["views"]["full_090"]["points"] == []
    ann.set_done("full_090", False)  # reopened: takes prompts again
    out = ann.click("full_000", 63.5, 60.5, True, "Torso", lift=False)
    assert "full_090" in {p["view"] for p in out["propagated"]}


def test_unlabelled_regions_largest_first(models, tmp_path):
    ann = Annotation(F.make_toy_scan(tmp_path / "r"), OnnxSamEngine(*models), autosave=False)
    lab = ann.labels("full_000")
    todo = (lab == IGNORE) & ann.pixels("full_000")["alpha"]  # the hat: no body part
    regs = unlabelled_regions(ann, "full_000")
    assert sum(r["n"] for r in regs) == int(todo.sum()) > 0
    ys, xs = np.nonzero(todo)
    r = regs[0]
    assert (r["x"], r["y"], r["x"] + r["w"], r["y"] + r["h"]) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


def test_review_disagreement_with_fused_labels_and_with_other_views(models, tmp_path):
    scan = F.make_toy_scan(tmp_path / "r")
    ann = Annotation(scan, OnnxSamEngine(*models), autosave=False)
    lab = ann.labels("full_000").copy()
    # Before fusion: the other views' labels warped in. Paint a wrong class on the torso.
    ann.stroke("full_000", "Left_Foot", 4, [[30.0, 60.0], [36.0, 60.0]], lift=False)  # this view only
    d = disagreement(ann, "full_000")
    assert d["source"] == "other views"
    painted = (ann.labels("full_000") == CLASS_ID["Left_Foot"])
    assert d["mask"][painted].mean() > 0.9 and d["mask"][~painted].mean() < 0.02
    # With `hcdata labels fuse` output: exactly the pixels that differ from it.
    fused = lab.copy()
    fused[10:20, 40:50] = np.where(lab[10:20, 40:50] != IGNORE, CLASS_ID["Hair"], IGNORE)
    fmt.write_png(scan / "labels_fused" / "full_000.png", fused)
    d = disagreement(ann, "full_000")
    own = ann.labels("full_000")
    want = (own != IGNORE) & (fused != IGNORE) & (own != fused) & ann.pixels("full_000")["alpha"]
    assert d["source"] == "labels_fused" and want.any()
    np.testing.assert_array_equal(d["mask"], want)
    assert d["share"] == pytest.approx(want.sum() / ((own != IGNORE) & (fused != IGNORE)
                                                     & ann.pixels("full_000")["alpha"]).sum())
