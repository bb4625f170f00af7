"""Engine (ONNX SAM / SAM2, classical), embedding cache, 3D propagation, label composition."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

from annotate.views import consistency  # noqa: E402
from annotate.engines import (ClassicalEngine, EmbeddingCache, EngineError, OnnxSamEngine,  # noqa: E402
                             PIXEL_MEAN, PIXEL_STD, make_engine)
from annotate.session import Annotation, AnnotationError, resolve_scan_dir, select_views  # noqa: E402
from hcdata.classes import CLASS_ID  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402


@pytest.fixture(scope="session")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    return {"sam": F.export_tiny_sam(root / "sam"),
            "sam_pre": F.export_tiny_sam(root / "sam_pre", preprocess=True),
            "sam2": F.export_tiny_sam2(root / "sam2")}


@pytest.fixture()
def toy(tmp_path):
    return F.make_toy_scan(tmp_path / "renders")


# ---------------------------------------------------------------- family detection
def test_family_detection_and_unknown_decoder(models, tmp_path):
    assert OnnxSamEngine(*models["sam"]).family == "sam"
    assert OnnxSamEngine(*models["sam_pre"]).in_graph_preprocess
    assert OnnxSamEngine(*models["sam2"]).family == "sam2"
    # EfficientSAM-style names: not supported, and the message says what is.
    import torch

    class Eff(torch.nn.Module):
        def forward(self, batched_images, batched_point_coords):
            return batched_images.mean() + batched_point_coords.mean()

    bad = tmp_path / "eff_decoder.onnx"
    torch.onnx.export(Eff(), (torch.zeros(1, 3, 8, 8), torch.zeros(1, 1, 2)), str(bad),
                      dynamo=False, opset_version=17,
                      input_names=["batched_images", "batched_point_coords"])
    with pytest.raises(EngineError, match="unknown decoder.*batched_point_coords.*orig_im_size"):
        OnnxSamEngine(models["sam"][0], bad)
    with pytest.raises(EngineError, match="not found"):
        OnnxSamEngine(tmp_path / "nope.onnx", models["sam"][1])
    # A SAM2 decoder with a SAM encoder: the encoder lacks the high-res outputs.
    with pytest.raises(EngineError, match="high_res_feats_0"):
        OnnxSamEngine(models["sam"][0], models["sam2"][1])
    assert isinstance(make_engine(), ClassicalEngine)
    with pytest.raises(EngineError, match="together"):
        make_engine(encoder=models["sam"][0])


def test_models_dir(models):
    enc, dec = models["sam"]
    eng = make_engine(models=enc.parent)
    assert eng.encoder_path == enc and eng.decoder_path == dec


# ---------------------------------------------------------------- preprocessing
@pytest.mark.parametrize("variant", ["sam", "sam_pre"])
def test_encoder_preprocessing_resize_normalize_pad(models, variant):
    """A 256×128 constant image: resized to 1024×512, normalized, zero padded on the right."""
    eng = OnnxSamEngine(*models[variant])
    img = np.zeros((256, 128, 3), np.uint8)
    img[:] = (200, 100, 50)
    emb = eng.encode(img)
    e = emb.arrays["image_embeddings"]
    assert e.shape == (1, 256, 64, 64) and emb.resized == (1024, 512)
    want = (np.array([200, 100, 50], np.float32) - PIXEL_MEAN) / PIXEL_STD  # RGB order
    for c in range(3):
        np.testing.assert_allclose(e[0, c, :, :31], want[c], atol=1e-3)  # image part
        np.testing.assert_allclose(e[0, c, :, 33:], 0.0, atol=1e-6)  # zero padding
        np.testing.assert_allclose(e[0, c + 3, :, :31], want[c], atol=1e-3)


def test_sam2_preprocessing_stretches(models):
    eng = OnnxSamEngine(*models["sam2"])
    img = np.full((100, 300, 3), 128, np.uint8)
    emb = eng.encode(img)
    want = (128 / 255 - 0.485) / 0.229
    np.testing.assert_allclose(emb.arrays["image_embed"][0, 0], want, atol=1e-3)  # no padding
    assert emb.arrays["high_res_feats_0"].shape == (1, 32, 256, 256)


# ---------------------------------------------------------------- decoding
@pytest.mark.parametrize("hw", [(512, 512), (256, 512), (300, 200)])
def test_decoder_coordinate_scaling(models, hw):
    h, w = hw
    eng = OnnxSamEngine(*models["sam"])
    emb = eng.encode(np.zeros((h, w, 3), np.uint8))
    x, y = 0.6 * w + 0.5, 0.3 * h + 0.5
    pred = eng.predict(emb, [[x, y]], [1])
    assert pred.n == 4 and pred.best == 2  # SAM's rule with one point: best multimask output
    for k, r in enumerate(F.RADII):
        want = F.expected_disc(h, w, x, y, r)
        assert F.iou(pred.masks[k], want) > 0.9, (k, F.iou(pred.masks[k], want))
    # A wrong scaling (e.g. no 1024 scaling) would move the disc away entirely.
    wrong = F.expected_disc(h, w, x * 1024 / max(h, w), y * 1024 / max(h, w), F.RADII[2])
    assert F.iou(pred.masks[2], wrong) < 0.2 or max(h, w) == 1024
    # The decoder's own full-size masks output agrees with our low-res postprocessing.
    raw = eng.dec.run(["masks"], {
        "image_embeddings": emb.arrays["image_embeddings"],
        "point_coords": np.array([[eng.to_model_coords(emb, [[x, y]])[0], [0, 0]]], np.float32),
        "point_labels": np.array([[1, -1]], np.float32),
        "mask_input": np.zeros((1, 1, 256, 256), np.float32),
        "has_mask_input": np.zeros(1, np.float32), "orig_im_size": np.array(hw, np.float32)})[0]
    assert raw.shape == (1, 4, h, w)
    assert F.iou(raw[0, 2] > 0, pred.masks[2]) > 0.97


def test_sam2_coordinate_scaling(models):
    eng = OnnxSamEngine(*models["sam2"])
    h, w = 200, 400
    emb = eng.encode(np.zeros((h, w, 3), np.uint8))
    pred = eng.predict(emb, [[100.5, 60.5]], [1])
    assert pred.n == 3 and pred.best == 1
    assert F.iou(pred.masks[1], F.expected_disc(h, w, 100.5, 60.5, F.RADII[2], "sam2")) > 0.9


def test_negative_points_holes_and_feedback(models):
    eng = OnnxSamEngine(*models["sam"])
    emb = eng.encode(np.zeros((512, 512, 3), np.uint8))
    p = eng.predict(emb, [[200.5, 200.5], [400.5, 400.5], [200.5, 200.5 + 5]], [1, 1, 0])
    m = p.masks[p.best]
    assert p.best == 0  # several points: the single-mask output
    assert not m[205, 200] and m[200, 200 + 20]  # hole from the negative point
    assert m[400, 400] and not m[300, 300]  # two disconnected parts
    fed = eng.predict(emb, [[200.5, 200.5]], [1], mask_input=p.low_res[0])
    np.testing.assert_allclose(fed.scores - np.array(F.IOUS), F.FEEDBACK_IOU, atol=1e-6)


def test_classical_engine_stays_in_scan_mask(toy):
    scan = load_scan(toy)
    eng = ClassicalEngine()
    rgb, alpha = scan.read("full_000", "rgb"), scan.read("full_000", "alpha") > 0
    parts = scan.read("full_000", "parts")
    head = parts == F.HEAD
    ys, xs = np.nonzero(head)
    pt = [[xs.mean() + 0.5, ys.mean() + 0.5]]
    pred = eng.predict(eng.encode(rgb), pt, [1], region=alpha)
    assert pred.n == 3 and not (pred.masks & ~alpha).any()
    m = pred.masks[pred.best]
    assert F.iou(m, head) > 0.6, F.iou(m, head)



def test_classical_engine_negative_click_on_every_positive_seed():
    """A negative click on the positive one leaves GrabCut no foreground sample: the seeds alone
    decide (nothing of the blob), no cv2.error (found by the effort bench)."""
    img = np.full((64, 64, 3), 40, np.uint8)
    img[29:32, 29:32] = (200, 30, 30)
    eng = ClassicalEngine()
    pred = eng.predict(eng.encode(img), [[30.5, 30.5], [30.5, 30.5]], [1, 0])
    assert not pred.masks[:, 29:32, 29:32].any()
    pred = eng.predict(eng.encode(img), [[30.5, 30.5]], [1])   # without the negative: the blob
    assert pred.masks[pred.best][29:32, 29:32].all()

# ---------------------------------------------------------------- cache
def test_embedding_cache_memory_disk_and_model_key(models, tmp_path):
    img = (np.random.default_rng(0).random((64, 48, 3)) * 255).astype(np.uint8)
    eng = OnnxSamEngine(*models["sam"])
    c = EmbeddingCache(eng, tmp_path / "cache", capacity=2)
    a = c.get(img)
    c.get(img)
    assert eng.encode_calls == 1 and c.hits["memory"] == 1
    eng2 = OnnxSamEngine(*models["sam"])  # fresh process, same weights: disk hit
    c2 = EmbeddingCache(eng2, tmp_path / "cache")
    b = c2.get(img)
    assert eng2.encode_calls == 0 and c2.hits["disk"] == 1
    np.testing.assert_array_equal(a.arrays["image_embeddings"], b.arrays["image_embeddings"])
    assert b.size == (64, 48) and b.resized == a.resized
    other = OnnxSamEngine(*models["sam_pre"])  # other weights: other key
    c3 = EmbeddingCache(other, tmp_path / "cache")
    c3.get(img)
    assert other.encode_calls == 1
    for i in range(3):  # LRU evicts the oldest in memory
        c.get(img + i + 1)
    assert len(c._mem) == 2


# ---------------------------------------------------------------- views, ids
def test_select_views_and_scan_ids(toy, tmp_path):
    scan = load_scan(toy)
    assert select_views(scan) == scan.view_names  # 4 <= 8: all of the full tier
    assert select_views(scan, "2") == ["full_000", "full_180"]
    assert select_views(scan, "full_090, full_000") == ["full_090", "full_000"]
    with pytest.raises(AnnotationError, match="unknown views"):
        select_views(scan, "full_045")
    renders = toy.parent
    assert resolve_scan_dir(renders, "toy") == toy.resolve()
    for bad in ["..", "../toy", "/etc", "toy/../toy", ".hidden", "a/b", "%2e%2e", ""]:
        with pytest.raises(AnnotationError):
            resolve_scan_dir(renders, bad)


# ---------------------------------------------------------------- 3D propagation
def _hand_click(toy):
    """Pixel centre on the left hand in the front view."""
    parts = load_scan(toy).read("full_000", "parts")
    ys, xs = np.nonzero(parts == F.HAND)
    i = np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2)
    return xs[i] + 0.5, ys[i] + 0.5


def _ray_sphere(scan_dir, view, x, y, sphere):
    """World point where the ray through image point (x, y) first meets ``sphere`` (by hand)."""
    meta = json.loads((Path(scan_dir) / "meta.json").read_text())
    cam = next(c for c in meta["cameras"] if c["name"] == view)
    K, w2c = np.array(cam["K"]), np.array(cam["w2c"])
    R, t = w2c[:3, :3], w2c[:3, 3]
    o = -R.T @ t                                          # camera centre in the world
    d = R.T @ np.array([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], 1.0])
    oc = o - np.asarray(sphere[0])
    a, b, c = d @ d, 2 * d @ oc, oc @ oc - sphere[1] ** 2
    s = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)      # the nearer root
    return o + s * d


def test_click_propagates_to_views_that_see_it(toy):
    ann = Annotation(toy, ClassicalEngine(), autosave=False)
    # A point on the hand's +X side, 45° off the front camera's axis: seen from the front and
    # from +X (full_090); hidden behind the torso from the back and behind the hand itself from -X.
    X = np.array([0.0, -0.2, 0.72]) + 0.14 * np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5)])
    x, y = F.project_world(toy, "full_000", X)
    x, y = np.floor(x) + 0.5, np.floor(y) + 0.5  # the centre of the clicked pixel: its depth is exact
    res = ann.click("full_000", x, y, True, "Left_Hand", lift=False)  # point propagation
    got = {p["view"]: (p["x"], p["y"]) for p in res["propagated"]}
    assert set(got) == {"full_090"}
    scan = load_scan(toy)
    # Exact reference: the pixel-centre ray hits the hand sphere analytically; its projection
    # is where the copy must land. Only the stored depth's 1e-4 quantization remains (~1e-3 px):
    # a pixel-corner lift or an integer-pixel / rounded projection is off by 0.1-0.7 px.
    want = F.project_world(toy, "full_090", _ray_sphere(toy, "full_000", x, y, F.SPHERES[2]))
    for v, (px, py) in got.items():
        assert abs(px - want[0]) < 0.01 and abs(py - want[1]) < 0.01, (px, py, want)
        assert scan.read(v, "parts")[int(py), int(px)] == CLASS_ID["Left_Hand"]
        pts = ann.state["views"][v]["points"]
        assert pts[-1]["from"] == {"view": "full_000", "id": res["id"]} and pts[-1]["class"] == 5
    # Deleting the clicked point drops its propagated copies; undo brings them back.
    ann.delete_point("full_000", res["id"])
    assert all(not ann.state["views"][v]["points"] for v in ann.views)
    ann.undo()
    assert len(ann.state["views"]["full_090"]["points"]) == 1
    # The side views see the torso's side, not its front-facing centre... but its +X flank:
    flank = np.array([0.5 * np.sqrt(0.5), -0.2, 0.5 * np.sqrt(0.5)])
    hit = ann.propagate_point("full_000", *F.project_world(toy, "full_000", flank))
    assert set(hit) == {"full_090"}


def test_visibility_tolerance_rejects_occluder():
    K, w2c = F.toy_camera(180, 96)
    depth, _parts, _rgb = F.raycast(K, w2c, 96)
    hand_front = np.array([0.0, -0.2, 0.72 + 0.14])
    assert consistency.visible_at(K, w2c, depth, hand_front) is None
    torso_back = np.array([0.0, -0.2, -0.5])
    # seen head-on from the back: the centre pixel passes the depth test, so the exact projection
    p = K @ (w2c[:3, :3] @ torso_back + w2c[:3, 3])
    assert consistency.visible_at(K, w2c, depth, torso_back) == pytest.approx((p[0] / p[2], p[1] / p[2]), abs=1e-9)


def test_label_propagation_prior(toy):
    ann = Annotation(toy, ClassicalEngine(), autosave=False, prior=False)
    # Paint the whole front view "Upper_Clothing" with the brush, mark it done.
    ann.stroke("full_000", "Upper_Clothing", 200, [[48, 48]])
    ann.set_done("full_000", True)
    assert (ann.labels("full_090") == 255).sum() > 0
    ann.set_prior_from("full_090")
    lab = ann.labels("full_090")
    scan = load_scan(toy)
    # The torso surface that both views see well gets the class; its far side stays unlabelled.
    depth = scan.read("full_090", "depth")
    cam = scan.camera("full_090")
    from hcdata.geometry import unproject_depth
    n = (unproject_depth(cam.K, cam.w2c, depth) - np.array(F.SPHERES[0][0])) / F.SPHERES[0][1]
    torso = scan.read("full_090", "parts") == F.TORSO
    front, back = torso & (n[..., 2] > 0.5), torso & (n[..., 2] < -0.1)
    assert front.sum() > 50 and back.sum() > 50
    assert (lab[front] == CLASS_ID["Upper_Clothing"]).mean() > 0.95
    assert (lab[back] == 255).all()
    # The view's own edits still win over the propagated prior.
    ann.stroke("full_090", "Torso", 3, [[30, 50]])
    assert ann.labels("full_090")[49, 29] == CLASS_ID["Torso"]


def test_compose_prior_masks_strokes_and_eraser(models, toy, monkeypatch):
    from annotate.state import reach

    # SAM's own candidates are cycled here; what a click may take is tests/test_annotate_spill.py
    monkeypatch.setattr(reach, "SPILL", False)
    ann = Annotation(toy, OnnxSamEngine(*models["sam"]), autosave=False)
    parts = load_scan(toy).read("full_000", "parts")
    alpha = load_scan(toy).read("full_000", "alpha") > 0
    lab0 = ann.labels("full_000")
    assert (lab0[~alpha] == 0).all()
    assert (lab0[parts == F.TORSO] == F.TORSO).all()
    hat = alpha & (parts == 255)
    assert hat.any() and (lab0[hat] == 255).all()  # no body part there: unlabelled
    x, y = 48.5, 60.5
    ann.click("full_000", x, y, True, "Upper_Clothing", propagate=False)
    lab = ann.labels("full_000")
    disc = F.expected_disc(96, 96, x, y, F.RADII[2]) & alpha
    assert (lab[disc] == CLASS_ID["Upper_Clothing"]).mean() > 0.9
    # A later class wins where masks overlap.
    ann.click("full_000", x + 6, y, True, "Apparel", propagate=False)
    assert ann.labels("full_000")[int(y), int(x + 6)] == CLASS_ID["Apparel"]
    # Cycling the multi-mask output changes the radius (outputs: 48, 24, 48, 72 in 1024 px).
    n0 = (ann.labels("full_000") == CLASS_ID["Apparel"]).sum()
    assert ann.cycle_mask("full_000", "Apparel") == 3
    assert (ann.labels("full_000") == CLASS_ID["Apparel"]).sum() > n0
    # Eraser restores the prior underneath.
    ann.stroke("full_000", None, 4, [[x + 6, y]])
    assert ann.labels("full_000")[int(y), int(x + 6)] == parts[int(y), int(x + 6)]
    # Undo everything back to the prior, redo once.
    while ann.undo():
        pass
    np.testing.assert_array_equal(ann.labels("full_000"), lab0)
    ann.redo()
    assert (ann.labels("full_000") == CLASS_ID["Upper_Clothing"]).any()


def test_one_decoder_call_per_click(models, toy):
    eng = OnnxSamEngine(*models["sam"])
    ann = Annotation(toy, eng, autosave=False)
    ann.labels("full_000")
    for i in range(4):
        ann.click("full_000", 40.5 + i, 50.5, True, "Apparel", propagate=False)
        ann.labels("full_000")
        assert eng.decode_calls == i + 1
    ann.undo()
    ann.labels("full_000")
    assert eng.decode_calls == 4  # the shorter chain is cached
    assert eng.encode_calls == 1


def test_headless_replay_matches(models, toy, tmp_path):
    eng = OnnxSamEngine(*models["sam"])
    ann = Annotation(toy, eng, cache_dir=tmp_path / "c")
    ann.click("full_000", *_hand_click(toy), True, "Apparel")
    ann.click("full_000", 40.5, 80.5, False, "Apparel")
    ann.stroke("full_090", "Hair", 3, [[40, 20], [50, 20]])
    paths = ann.flush(all_views=True)
    assert len(paths) == 4
    saved = json.loads(ann.prompts_path.read_text())
    first = {v: ann.labels(v).copy() for v in ann.views}
    other = F.make_toy_scan(tmp_path / "r2")
    rep = Annotation(other, OnnxSamEngine(*models["sam"]), resume=False)
    rep.load_prompts(saved)
    for v in rep.views:
        np.testing.assert_array_equal(rep.labels(v), first[v])
    with pytest.raises(AnnotationError, match="not among"):
        rep.load_prompts({"views": {"full_045": []}})
    with pytest.raises(AnnotationError, match="class"):
        rep.load_prompts({"full_000": [{"x": 1, "y": 1, "positive": True, "class": 99}]})


# ---------------------------------------------------------------- a synthetic human, really rendered
@pytest.fixture(scope="module")
def human(tmp_path_factory):
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("PYGLET_HEADLESS", "1")
    synth = pytest.importorskip("hcdata.synth")
    render = pytest.importorskip("hcdata.render")
    from hcdata.renders import list_scans
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans

    root = tmp_path_factory.mktemp("human")
    synth.write_samples(root / "samples", 1, seed=0)
    res = render.render_all(discover_scans(root / "samples"), root / "renders",
                            render.RenderOptions(rig=RigConfig(width=128, height=128),
                                                 passes=("rgb", "alpha", "depth", "parts")))
    if res[0].status != "rendered":
        pytest.fail(f"rendering the synthetic human failed: {res[0].reason}")
    return list_scans(root / "renders")[0]


def test_left_hand_click_propagates_on_synthetic_human(human):
    """A positive click on the subject's left hand lands on the left hand (per the body part
    map) in the other views that see it, and is dropped where it is occluded."""
    import cv2

    scan = load_scan(human)
    ann = Annotation(human, ClassicalEngine(), autosave=False)
    hand = CLASS_ID["Left_Hand"]
    # The source: the labelled view that shows most of the left hand; click its most interior pixel.
    src = max(ann.views, key=lambda v: (scan.read(v, "parts") == hand).sum())
    m = (scan.read(src, "parts") == hand).astype(np.uint8)
    dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    iy, ix = np.unravel_index(np.argmax(dist), dist.shape)
    res = ann.click(src, ix + 0.5, iy + 0.5, True, "Left_Hand", lift=False)
    landed = {p["view"]: (p["x"], p["y"]) for p in res["propagated"]}
    assert landed, "the click reached no other view"
    for v, (x, y) in landed.items():
        assert scan.read(v, "parts")[int(y), int(x)] == hand, (v, x, y)
    # Every view it skipped really does not see that surface point: it is out of frame, or the
    # view's depth there is nearer (something occludes it). At least one skip is an occlusion.
    cam = scan.camera(src)
    X = consistency.lift(cam.K, cam.w2c, scan.read(src, "depth"), ix + 0.5, iy + 0.5)
    occluded = []
    for v in ann.views:
        if v == src or v in landed:
            continue
        c = scan.camera(v)
        from hcdata.geometry import project
        (uv,), (z,) = project(c.K, c.w2c, X[None])
        jx, jy = int(np.floor(uv[0])), int(np.floor(uv[1]))
        if not (0 <= jx < c.width and 0 <= jy < c.height):
            continue
        d = scan.read(v, "depth")[max(jy - 1, 0):jy + 2, max(jx - 1, 0):jx + 2]
        assert (d[d > 0] < z - consistency.DEPTH_TOL).all(), (v, z, d)
        occluded.append(v)
    assert occluded, "expected the hand to be hidden in some labelled view"
    hidden = [v for v in ann.views if (scan.read(v, "parts") == hand).sum() == 0]
    assert set(hidden) <= set(occluded)
