"""hcdata report: rows, flags and their reasons, the page (escaping, Debian chromium), the cache,
and the exclusion list honoured by pack and reported by verify.

The dataset: the session's three rendered synth humans, plus one of them rendered again with
its body.obj moved 15 cm (the renderer's real scan-to-body check has to catch it), labels +
fusion/scores files on one scan, a failed and an unfinished scan, a folder with a bad name,
and HTML in data fields.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from hcdata import format as fmt

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SHIFT = 0.15  # metres: the synth humans are in metres (about 1.7 m tall)
EVIL = "<script>alert(1)</script>"
LABELLED_VIEWS = ("full_000", "full_003", "full_006", "full_009")


def _moved_scan(sample: Path, out: Path) -> Path:
    d = out / "moved_15cm"
    shutil.copytree(sample, d)
    body = trimesh.load(d / "body.obj", process=False)
    body.vertices = body.vertices + np.array([SHIFT, 0.0, 0.0])
    body.export(d / "body.obj")
    return d


@pytest.fixture(scope="module")
def dataset(rendered, sample_scans, tmp_path_factory) -> Path:
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans

    root = tmp_path_factory.mktemp("curation")
    renders = root / "renders"
    renders.mkdir()
    for d in sorted(rendered.iterdir()):
        if d.is_dir():
            shutil.copytree(d, renders / d.name)
    scans = root / "scans"
    scans.mkdir()
    _moved_scan(sample_scans / "synth_000_000", scans)
    res = render_all(discover_scans(scans), renders, RenderOptions(rig=RigConfig(width=64, height=64)))
    assert [r.status for r in res] == ["rendered"], [r.reason for r in res]
    # labels on synth_000_001: the body-prior part map of 4 views, unlabelled below the waist
    s1 = renders / "synth_000_001"
    for v in LABELLED_VIEWS:
        lab = fmt.read_png(s1 / "parts" / f"{v}.png").copy()
        lab[lab.shape[0] // 2:] = 255
        fmt.write_png(s1 / "labels" / f"{v}.png", lab)
    (s1 / "annotation").mkdir()
    fmt.atomic_write_json(s1 / "annotation" / "record.json", {"label_source": "manual", "n_clicks": 3})
    fmt.atomic_write_json(s1 / "annotation" / "fusion.json", {
        "format": "humancrafter-fusion", "version": 1, "input": "labels", "labelled_views": list(LABELLED_VIEWS),
        "agreement": 0.62, "consistency": 0.95, "outliers": ["full_003", EVIL]})
    fmt.atomic_write_json(s1 / "annotation" / "scores.json", {
        "format": "humancrafter-label-scores", "version": 1, "sets": {"labels": {
            "consistency": 0.95, "views": 4,
            "against": {"gt_labels": {"miou": 0.7, "per_class_iou": {"Torso": 0.8, "Face_Neck": 0.6}}}}}})
    # HTML in a data field, a failed scan, an unfinished one, a folder name that is no id
    meta = json.loads((renders / "synth_000_002" / "meta.json").read_text())
    meta["source"]["mesh"] = f"/data/{EVIL}.obj"
    fmt.atomic_write_json(renders / "synth_000_002" / "meta.json", meta)
    fmt.atomic_write_json(renders / "failures.json", [
        {"scan_id": "broken_01", "source": "/scans/broken_01", "reason": f"mesh has no faces {EVIL}"}])
    (renders / "half_done" / "rgb").mkdir(parents=True)
    (renders / "odd_meta").mkdir()  # valid JSON, format and version, wrong structure
    fmt.atomic_write_json(renders / "odd_meta" / "meta.json", {
        "format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "scan_id": "odd_meta", "cameras": [],
        "source": "oops"})
    (renders / "bad name&<b>").mkdir()
    return renders


@pytest.fixture(scope="module")
def report(dataset, tmp_path_factory):
    from hcdata.report.build import build_report

    out = tmp_path_factory.mktemp("report")
    res = build_report(dataset, out, workers=1)
    return res, {r["id"]: r for r in res.rows}


def _flags(row) -> set[str]:
    return {f for f, _ in row["flags"]}


# ------------------------------------------------------------------------- flags and rows

def test_misaligned_rule_numbers_by_hand():
    from hcdata.report.flags import misaligned

    base = {"body_size": 2.0, "s2b_median": 0.049, "s2b_p95": 0.15}
    assert misaligned(base) is None  # 2.45 % < 2.5 %, 7.5 % < 8 %
    assert "median 0.051 = 2.5% " in misaligned({**base, "s2b_median": 0.051})  # 2.55 %
    assert "p95 0.170 = 8.5%" in misaligned({**base, "s2b_p95": 0.17})
    assert misaligned({"s2b_median": None, "s2b_p95": None, "misaligned_stored": True})


def test_body_moved_15cm_is_flagged_by_the_real_distance(dataset, report):
    """The reference: exact closest points on the body's triangles (trimesh, brute force) for
    400 scan vertices, against the body size by hand; the report's numbers come from render."""
    _, rows = report
    meta = fmt.read_meta(dataset / "moved_15cm")
    with np.load(dataset / "moved_15cm" / "body.npz") as z:
        body = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
    src = trimesh.load(next(Path(meta["source"]["mesh"]).parent.glob("*.ply")), process=False)
    T = np.array(meta["normalization"]["source_to_normalized"])
    pts = src.vertices @ T[:3, :3].T + T[:3, 3]
    pts = pts[np.random.default_rng(0).choice(len(pts), 400, replace=False)]
    _, dist, _ = trimesh.proximity.closest_point_naive(body, pts)
    size = np.ptp(body.vertices, axis=0).max()
    ref_median = float(np.median(dist))
    assert ref_median > 0.025 * size  # the reference says misaligned
    r = rows["moved_15cm"]
    assert "misaligned" in _flags(r)
    assert r["s2b_median"] == pytest.approx(ref_median, rel=0.15, abs=0.004)
    why = dict(r["flags"])["misaligned"]
    assert f"median {r['s2b_median']:.3f} = {r['s2b_median'] / size:.1%} of the body size" in why
    assert "misaligned" not in _flags(rows["synth_000_000"])  # the same scan with its own body


def test_every_scan_has_a_row_with_its_flags(report):
    res, rows = report
    assert sorted(rows) == ["broken_01", "half_done", "moved_15cm", "odd_meta", "synth_000_000",
                            "synth_000_001", "synth_000_002"]
    assert _flags(rows["moved_15cm"]) >= {"misaligned", "duplicate"}
    assert _flags(rows["synth_000_000"]) == {"duplicate", "unlabelled", "untextured"}
    assert "moved_15cm" in dict(rows["synth_000_000"]["flags"])["duplicate"]
    assert _flags(rows["synth_000_001"]) == {"inconsistent", "untextured"}
    assert "fusion agreement 0.620 < 0.90" in dict(rows["synth_000_001"]["flags"])["inconsistent"]
    assert _flags(rows["synth_000_002"]) == {"unlabelled"}  # textured, own mesh
    assert _flags(rows["broken_01"]) == {"failed"} and "no faces" in dict(rows["broken_01"]["flags"])["failed"]
    assert _flags(rows["half_done"]) == {"failed"}
    assert _flags(rows["odd_meta"]) == {"failed"} and rows["odd_meta"]["status"] == "invalid"
    assert "odd_meta/meta.json: passes must be a list" in dict(rows["odd_meta"]["flags"])["failed"]
    assert any("bad name" in p and "not a valid scan id" in p for p in res.problems)
    assert res.flag_counts()["failed"] == 3


def test_label_columns_from_the_files(dataset, report):
    _, rows = report
    r = rows["synth_000_001"]
    assert sorted(r["labelled"]) == sorted(LABELLED_VIEWS) and r["n_views"] == 36
    ref = np.zeros(256, np.int64)  # pixel counts straight from the PNGs with cv2
    for v in LABELLED_VIEWS:
        ref += np.bincount(cv2.imread(str(dataset / "synth_000_001" / "labels" / f"{v}.png"),
                                      cv2.IMREAD_UNCHANGED).ravel(), minlength=256)
    assert r["class_pixels"] == ref[:28].tolist()
    assert r["label_source"] == ["manual", "fused"]
    assert (r["agreement"], r["consistency"]) == (0.62, 0.95)
    assert r["outliers"] == ["full_003"]  # names that are no view are dropped
    assert r["per_class_iou"]["Torso"] == 0.8


def test_page_escapes_data_and_lists_every_scan(report):
    res, rows = report
    page = res.page.read_text()
    assert EVIL not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<b>bad name" not in page
    for sid in rows:
        assert f'id="scan-{sid}"' in page
    assert page.count("<svg") >= 4  # the four plots, inline
    assert "hcdata annotate --scan synth_000_001 --renders" in page
    assert "Content-Security-Policy" in page and "http" not in page.split("<svg", 1)[0].replace(
        'http-equiv', '')  # no network reference before the plots


def test_thumbnails_cached_until_the_scan_changes(dataset, tmp_path):
    from hcdata.report.build import build_report

    build_report(dataset, tmp_path, workers=1)
    thumb = tmp_path / "thumbs" / "synth_000_001.png"
    first = thumb.stat().st_mtime_ns
    other = (tmp_path / "thumbs" / "synth_000_002.png").stat().st_mtime_ns
    build_report(dataset, tmp_path, workers=1)
    assert thumb.stat().st_mtime_ns == first  # warm: not re-made
    lab = dataset / "synth_000_001" / "labels" / "full_000.png"
    old = fmt.read_png(lab)
    try:
        fmt.write_png(lab, np.full_like(old, 255))  # a view loses its labels
        res = build_report(dataset, tmp_path, workers=2)
        row = next(r for r in res.rows if r["id"] == "synth_000_001")
        assert "full_000" not in row["labelled"] and thumb.stat().st_mtime_ns != first
        assert (tmp_path / "thumbs" / "synth_000_002.png").stat().st_mtime_ns == other
    finally:
        fmt.write_png(lab, old)


# ------------------------------------------------------------------------- exclusion list

def test_exclude_flagged_then_pack_leaves_them_out(dataset, tmp_path):
    from typer.testing import CliRunner

    from hcdata.cli import app
    from hcdata.shards.pack import default_exclude_path, pack, read_exclude_list
    from hcdata.shards.verify import excluded_scans, verify

    excl = default_exclude_path(dataset)
    assert excl == dataset / "exclude.txt"  # the renders folder owns its list (issue 21)
    run = CliRunner().invoke(app, ["report", str(dataset), "--out", str(tmp_path / "rep"),
                                   "--exclude-flagged", "misaligned,failed", "-j", "1"])
    assert run.exit_code == 0, run.output
    try:
        listed = read_exclude_list(excl)
        assert sorted(listed) == ["broken_01", "half_done", "moved_15cm", "odd_meta"]
        assert listed["moved_15cm"].startswith("misaligned: scan-to-body median")
        shards = tmp_path / "shards"
        rep = pack(dataset, shards, passes=["rgb", "alpha"], progress=False)  # default file picked up
        index = json.loads((shards / "index.json").read_text())
        assert sorted(index["scans"]) == ["synth_000_000", "synth_000_001", "synth_000_002"]
        assert sorted(index["excluded"]["scans"]) == ["broken_01", "half_done", "moved_15cm", "odd_meta"]
        assert [s for s, _ in rep.invalid] == ["bad name&<b>"]  # half_done is excluded, not "skipped"
        assert verify(shards, data=False) == [] and "moved_15cm" in excluded_scans(shards)
        # a packed scan excluded by hand afterwards: dropped from the manifest, shard kept
        excl.write_text(excl.read_text() + "synth_000_002 hand: pose is odd  # second look\n")
        pack(dataset, shards, passes=["rgb", "alpha"], progress=False)
        index = json.loads((shards / "index.json").read_text())
        assert "synth_000_002" not in index["scans"]
        assert excluded_scans(shards)["synth_000_002"] == "hand: pose is odd"
        assert any("synth_000_002" in s.get("superseded", []) for s in index["shards"].values())
        assert verify(shards, data=False) == []
        out = CliRunner().invoke(app, ["verify", str(shards), "--quick"])
        assert out.exit_code == 0 and "excluded: synth_000_002: hand: pose is odd" in out.output
        # --no-exclude packs it again
        pack(dataset, shards, passes=["rgb", "alpha"], progress=False, exclude=False)
        index = json.loads((shards / "index.json").read_text())
        assert "moved_15cm" in index["scans"] and index["excluded"] == {}
        # a manifest that lists an excluded scan is a problem for verify
        index["excluded"] = {"file": "x", "scans": {"moved_15cm": "misaligned"}}
        fmt.atomic_write_json(shards / "index.json", index)
        assert [str(p) for p in verify(shards, data=False)] == [
            "index.json scans/moved_15cm: on the exclusion list but still listed"]
    finally:
        excl.unlink(missing_ok=True)


def test_bad_exclusion_line_names_file_and_line(tmp_path):
    from hcdata.shards.pack import read_exclude_list

    p = tmp_path / "exclude.txt"
    p.write_text("# c\nok_1 fine\n../etc/passwd nope\n")
    with pytest.raises(ValueError, match=r"exclude.txt:3: .*not a scan id"):
        read_exclude_list(p)


# ------------------------------------------------------------------------- in the browser

@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian chromium at /usr/bin/chromium")
def test_page_in_chromium(report, tmp_path):
    from playwright.sync_api import sync_playwright

    res, rows = report
    errors, requests = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("console", lambda m: errors.append(m.text) if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("dialog", lambda d: errors.append(f"dialog {d.message}"))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(res.page.as_uri())
            page.wait_for_load_state("load")
            ids = page.eval_on_selector_all("#scans tbody tr", "rs => rs.map(r => r.id.slice(5))")
            assert sorted(ids) == sorted(rows)
            assert page.text_content("#count") == f"{len(rows)} of {len(rows)} scans shown"
            assert "misaligned" in page.get_attribute("#scan-moved_15cm", "data-flags")
            assert page.eval_on_selector_all("img.t", "is => is.every(i => i.naturalWidth > 0)")
            page.check("#bar input[value=misaligned]")
            assert page.text_content("#count") == f"1 of {len(rows)} scans shown"
            assert page.is_visible("#scan-moved_15cm") and not page.is_visible("#scan-synth_000_002")
            page.uncheck("#bar input[value=misaligned]")
            page.fill("#q", "agreement 0.620")
            assert page.text_content("#count") == f"1 of {len(rows)} scans shown"
            page.fill("#q", "")
            page.click("#scans th:nth-child(2)")  # sort by scan id, then reverse
            order = page.eval_on_selector_all("#scans tbody tr", "rs => rs.map(r => r.id.slice(5))")
            assert order == sorted(rows)
            page.click("#scans th:nth-child(2)")
            assert page.eval_on_selector_all("#scans tbody tr", "rs => rs.map(r => r.id.slice(5))") == order[::-1]
            page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        finally:
            browser.close()
    assert errors == []
    assert all(u.startswith("file://") for u in requests), requests


def test_sheets_and_cli_errors(dataset, tmp_path):
    from typer.testing import CliRunner

    from hcdata.cli import app
    from hcdata.report.build import build_report

    res = build_report(dataset, tmp_path / "rep", workers=1, sheets=True)
    sheet = tmp_path / "rep" / "sheets" / "synth_000_001.png"
    img = fmt.read_png(sheet)
    assert img.shape[0] == 18 + 36 * 96  # every view, preview's layout
    assert 'href="sheets/synth_000_001.png"' in res.page.read_text()
    assert not (tmp_path / "rep" / "sheets" / "broken_01.png").exists()
    run = CliRunner().invoke(app, ["report", str(dataset), "--out", str(tmp_path / "r2"),
                                   "--exclude-flagged", "misaligned,wobbly"])
    assert run.exit_code == 2 and "flags are misaligned" in run.output
    assert not (dataset / "exclude.txt").exists()


@pytest.mark.timeout(120, method="thread")  # a hang ends the run loudly instead of stalling CI
def test_worker_pool_after_an_in_process_render(rendered, tmp_path):
    """More than 8 scans go to the worker pool. Built in this process after renders (GL context,
    writer threads), a forked pool hung for good (bench_report, 60 scans); rows must equal the
    serial path's."""
    from hcdata.report.collect import collect

    src = sorted(d for d in rendered.iterdir() if (d / fmt.META_FILE).is_file())[0]
    renders = tmp_path / "renders"
    renders.mkdir()
    meta = json.loads((src / fmt.META_FILE).read_text())
    for i in range(12):
        d = renders / f"scan_{i:02d}"
        d.mkdir()
        for p in src.iterdir():
            if p.name != fmt.META_FILE:
                os.symlink(p, d / p.name)
        (d / fmt.META_FILE).write_text(json.dumps(dict(meta, scan_id=d.name)))
    pooled, _ = collect(renders, tmp_path / "a", workers=2)
    serial, _ = collect(renders, tmp_path / "b", workers=1)
    assert [r["id"] for r in pooled] == [f"scan_{i:02d}" for i in range(12)]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "thumb"} for r in rows]  # noqa: E731
    assert strip(pooled) == strip(serial)
