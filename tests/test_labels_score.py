"""Label scores against a confusion counted by hand; mask propagation; the labels CLI."""
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata import format as fmt
from hcdata.cli import app
from hcdata.labels.score import confusion, score_sets
from hcdata.labels.surface import propagate_mask
from hcdata.renders import load_scan

from test_labels import LABEL_VIEWS, gt_faces, gt_map

U = 255


def test_scores_match_a_confusion_counted_by_hand():
    ref = np.array([[0, 0, 1, 1],
                    [0, 2, 2, 1],
                    [U, 2, 2, U]], np.uint8)
    pred = np.array([[0, 1, 1, 1],
                     [0, 2, U, 1],
                     [2, 2, 1, 7]], np.uint8)
    # evaluated: the 10 pixels ref labels. By hand, (ref, pred):
    # class 0: (0,0) (0,1) (0,0)          -> TP 2, FN 1 (as 1)
    # class 1: (1,1) (1,1) (1,1)          -> TP 3
    # class 2: (2,2) (2,U) (2,2) (2,1)    -> TP 2, 1 miss, 1 as class 1
    c = confusion(pred, ref)
    assert c.sum() == 10 and c[0, 0] == 2 and c[0, 1] == 1 and c[1, 1] == 3
    assert c[2, 2] == 2 and c[2, 28] == 1 and c[2, 1] == 1 and c[:, 7].sum() == 0
    s = score_sets([pred], [ref])
    assert s["coverage"] == pytest.approx(9 / 10)
    assert s["accuracy"] == pytest.approx(7 / 10)
    # IoU: 0 -> 2/(3+2-2)=2/3; 1 -> 3/(3+5-3)=3/5; 2 -> 2/(4+2-2)=1/2
    iou = s["per_class_iou"]
    assert iou == pytest.approx({"Background": 2 / 3, "Apparel": 3 / 5, "Face_Neck": 1 / 2})
    assert s["miou"] == pytest.approx((2 / 3 + 3 / 5 + 1 / 2) / 3)
    # dicts of views: only common views count
    assert score_sets({"a": pred, "b": ref}, {"a": ref})["accuracy"] == pytest.approx(7 / 10)


def test_score_rejects_bad_ids():
    with pytest.raises(ValueError):
        confusion(np.full((2, 2), 30, np.uint8), np.zeros((2, 2), np.uint8))


def test_a_garment_clicked_in_front_shows_up_in_the_back(rendered):
    d = sorted(p for p in rendered.iterdir() if p.is_dir())[0]
    scan = load_scan(d)
    per_face = gt_faces(scan.scan_id)
    front = gt_map(scan, "full_000", per_face)
    cls = int(np.bincount(front[front > 0]).argmax())  # the largest part seen from the front
    targets = {"upper_000": 0.95, "full_001": 0.9, "full_003": 0.7, "full_006": 0.0}  # min recall
    out = propagate_mask(scan, "full_000", front == cls, list(targets), n_points=4)
    for v, recall in targets.items():
        truth = gt_map(scan, v, per_face) == cls
        m = out[v]["mask"]
        # the garment's triangles the front saw: precise, and most of what the target sees of
        # the garment (the back shows only the sides the front saw too)
        assert (m & truth).sum() / m.sum() > 0.98, v
        assert (m & truth).sum() / truth.sum() > recall, v
        pts = out[v]["points"]
        assert len(pts) == 4 and m[pts[:, 1].astype(int), pts[:, 0].astype(int)].all()
    import cv2

    dist = cv2.distanceTransform(out["upper_000"]["mask"].astype(np.uint8), cv2.DIST_L2, 5)
    x, y = out["upper_000"]["points"][0].astype(int)
    assert dist[y, x] == dist.max()  # the first point is the interior-most one
    again = propagate_mask(scan, "full_000", front == cls, ["full_006"], n_points=4)
    assert np.array_equal(again["full_006"]["points"], out["full_006"]["points"])  # seeded


def test_cli_fuse_and_score_write_their_records(rendered, tmp_path):
    src = sorted(p for p in rendered.iterdir() if p.is_dir())[0]
    root = tmp_path / "r"
    shutil.copytree(src, root / src.name)
    scan = load_scan(root / src.name)
    per_face = gt_faces(scan.scan_id)
    for v in LABEL_VIEWS:
        fmt.write_png(fmt.label_path(scan.path, v), gt_map(scan, v, per_face))
    for v in scan.view_names:  # a reference set for score, all 36 views
        fmt.write_png(scan.path / "gt_faces" / f"{v}.png", gt_map(scan, v, per_face))
    r = CliRunner().invoke(app, ["labels", "fuse", str(root)])
    assert r.exit_code == 0, r.output
    fusion = json.loads((scan.path / "annotation" / "fusion.json").read_text())
    assert fusion["format"] == "humancrafter-fusion" and fusion["labelled_views"] == sorted(LABEL_VIEWS)
    assert fusion["agreement"] == 1.0 and fusion["outliers"] == []
    r = CliRunner().invoke(app, ["labels", "score", str(root), "--against", "gt_faces", "--against", "parts"])
    assert r.exit_code == 0, r.output
    assert "labels_fused" in r.output and "mIoU" in r.output
    scores = json.loads((scan.path / "annotation" / "scores.json").read_text())
    fused = scores["sets"]["labels_fused"]
    assert fused["views"] == 36 and fused["consistency"] > 0.995
    # the labelled views are exact; fusion reproduces them and fills the other views
    assert scores["sets"]["labels"]["against"]["gt_faces"]["miou"] == 1.0
    assert fused["against"]["gt_faces"]["accuracy"] > 0.98
    r = CliRunner().invoke(app, ["labels", "score", str(root), "--labels", "../x"])
    assert r.exit_code != 0 and "folder name" in r.output
    r = CliRunner().invoke(app, ["labels", "fuse", str(root), "--scan", "nope"])
    assert r.exit_code == 2
