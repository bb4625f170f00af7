"""Every consumer on an ingested capture (no scan passes: depth, normal, face_id): load_scan,
annotate's 3D propagation (through the body inside the mask), labels fuse (through the body's
vertices) and score, report, pack of several renders folders (scans and captures), verify, and the
trainer's data loader mixing both."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata.renders import load_scan

SIZE = 64


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    from hcdata.ingest import IngestOptions, discover, ingest_all
    from hcdata.ingest.synthetic import write_capture
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples

    root = tmp_path_factory.mktemp("consumers")
    write_capture(root / "caps" / "studio", "multiview", n_cameras=5, photo_size=(240, 180), seed=5)
    caps = root / "captures"
    res = ingest_all(discover(root / "caps", "multiview"), caps, IngestOptions(size=SIZE))
    assert [r.status for r in res] == ["rendered"], [r.reason for r in res]
    write_samples(root / "samples", 1, seed=4)
    scans = root / "scans"
    res = render_all(discover_scans(root / "samples"), scans, RenderOptions(rig=RigConfig(width=SIZE, height=SIZE)))
    assert [r.status for r in res] == ["rendered"], [r.reason for r in res]
    return {"root": root, "captures": caps, "scans": scans, "cap": caps / "studio_000000"}


def test_load_scan_without_scan_passes(folders):
    scan = load_scan(folders["cap"])
    assert not scan.has_scan_passes and load_scan(folders["scans"] / "synth_004_000").has_scan_passes
    v = scan.view_names[0]
    with pytest.raises(KeyError, match="not rendered"):
        scan.read(v, "depth")
    d, a, b = scan.surface_depth(v), scan.read(v, "alpha") > 0, scan.read(v, "body_depth")
    assert (d[~a] == 0).all() and np.array_equal(d[a], b[a]) and (d > 0).sum() > 100


def test_annotate_propagates_through_the_body(folders, tmp_path):
    """A click on the torso of one full view reaches the other full views that see that body
    surface (lifted through body_depth inside the mask), and labels land there."""
    import shutil

    from annotate.engines import ClassicalEngine
    from annotate.session import Annotation
    from hcdata.classes import CLASS_ID

    d = tmp_path / "r" / "studio_000000"
    shutil.copytree(folders["cap"], d)
    scan = load_scan(d)
    full = [v for v in scan.view_names if v.startswith("full_")]
    ann = Annotation(d, ClassicalEngine(), views=full, autosave=False, prior=False)
    parts = scan.read(full[0], "parts")
    ys, xs = np.nonzero(parts == CLASS_ID["Torso"])
    k = len(ys) // 2
    out = ann.click(full[0], xs[k] + 0.5, ys[k] + 0.5, True, "Upper_Clothing")
    got = {p["view"] for p in out["propagated"]}
    assert len(got) >= 1, out
    assert any((ann.labels(v) == CLASS_ID["Upper_Clothing"]).any() for v in got)


def test_fuse_through_the_body_and_score(folders, tmp_path):
    """Labels of two full views fused on the body's vertices reach every view: on the body they
    match the parts pass (what those labels were made from), 0 off the mask, 255 in the mask
    off the body except in the labelled views, which keep their own there."""
    import shutil

    from hcdata.cli import app
    from hcdata.classes import IGNORE
    from hcmodel.data import auto_labels

    r = tmp_path / "r"
    shutil.copytree(folders["captures"], r)
    d = r / "studio_000000"
    scan = load_scan(d)
    full = [v for v in scan.view_names if v.startswith("full_")]
    assert auto_labels(d, full[:2]) == full[:2]
    res = CliRunner().invoke(app, ["labels", "fuse", str(r)])
    assert res.exit_code == 0, res.output
    fusion = json.loads((d / "annotation" / "fusion.json").read_text())
    assert fusion["surface"] == "body" and fusion["agreement"] > 0.97, fusion
    agree = []
    for v in scan.view_names:
        f = fmt_read(d / "labels_fused" / f"{v}.png")
        a, parts = scan.read(v, "alpha") > 0, scan.read(v, "parts")
        body = scan.surface_depth(v) > 0
        assert (f[~a] == 0).all()
        if v not in full[:2]:
            assert (f[a & ~body] == IGNORE).all()
        sel = body & (f != IGNORE)
        if v not in full[:2] and sel.sum() > 50:
            agree.append((f[sel] == parts[sel]).mean())
    assert len(agree) >= 6 and np.median(agree) > 0.85, agree
    res = CliRunner().invoke(app, ["labels", "score", str(r)])
    assert res.exit_code == 0, res.output
    scores = json.loads((d / "annotation" / "scores.json").read_text())
    c = scores["sets"]["labels_fused"]["consistency"]
    assert c is not None and c > 0.8  # fused labels agree across views through the body


def fmt_read(path):
    from hcdata import format as fmt

    return fmt.read_png(path)


def test_report_on_captures(folders, tmp_path):
    from hcdata.report.build import build_report

    res = build_report(folders["captures"], tmp_path / "rep", workers=1)
    row = next(r for r in res.rows if r["id"] == "studio_000000")
    assert row["layout"] == "multiview" and row["status"] == "rendered", row
    assert [f for f, _why in row["flags"]] == ["unlabelled"], row["flags"]  # not misaligned, no duplicates
    assert not res.problems


def test_pack_several_folders_verify_and_train(folders, tmp_path):
    from hcdata.cli import app
    from hcdata.shards import open_shards
    from hcdata.shards.verify import verify
    from hcmodel.config import tiny_config
    from hcmodel.data import ShardViews

    out = tmp_path / "shards"
    res = CliRunner().invoke(app, ["pack", str(folders["scans"]), str(folders["captures"]), "--out", str(out),
                                   "-q", "--val-ratio", "0"])
    assert res.exit_code == 0, res.output
    index = json.loads((out / "index.json").read_text())
    layouts = {sid: e["layout"] for sid, e in index["scans"].items()}
    assert layouts["studio_000000"] == "multiview" and set(layouts.values()) == {"multiview", "generic"}, layouts
    assert index["scans"]["studio_000000"]["passes"] == ["rgb", "alpha", "body_normal", "body_depth", "parts"]
    assert verify(out) == []
    res = CliRunner().invoke(app, ["verify", str(out)])
    assert res.exit_code == 0, res.output
    # packing again: both folders already packed, nothing new
    res = CliRunner().invoke(app, ["pack", str(folders["scans"]), str(folders["captures"]), "--out", str(out), "-q"])
    assert res.exit_code == 0 and res.output.count("0 already packed") == 0, res.output
    ss = open_shards(out)
    assert ss.read("studio_000000", [0], ["rgb"])["rgb"].shape == (1, SIZE, SIZE, 3)
    c = tiny_config(["data.resolution=32", "data.num_workers=0", "data.num_targets=2", "data.num_label_views=0"])
    ds = ShardViews(out, "train", c, 32)
    seen = set()
    for i in range(len(ds)):
        s = ds[(i, 0)]
        seen.add(s["scan_id"])
        assert s["images"].shape == (1, 3, 32, 32) and s["target_images"].shape == (2, 3, 32, 32)
        n = s["body_prior"][0].norm(dim=0)
        assert ((n > 0.5) & (n < 1.05)).float().mean() > 0.02  # the capture has its body prior too
    assert "studio_000000" in seen and len(seen) == 2
