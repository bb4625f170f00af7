"""Render stage: geometric consistency of the passes, robustness, resumability."""
import json
import shutil

import numpy as np
import pytest

from hcdata import format as fmt, geometry
from hcdata.classes import CLASS_ID
from hcdata.render import RenderOptions, render_all, select_part
from hcdata.renders import list_scans, load_scan
from hcdata.scans import discover_scans

from conftest import small_rig


def world_points(scan, view):
    cam = scan.camera(view)
    return geometry.unproject_depth(cam.K, cam.w2c, scan.read(view, "depth"))


def reprojection_errors(scan, src, dst):
    """Relative depth error of src's pixels seen in dst, and the fraction that land on dst."""
    pts = world_points(scan, src)
    pts = pts[np.isfinite(pts[..., 0])]
    cam = scan.camera(dst)
    uv, z = geometry.project(cam.K, cam.w2c, pts)
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (ix >= 0) & (iy >= 0) & (ix < cam.width) & (iy < cam.height) & (z > 0)
    depth = scan.read(dst, "depth")
    d = depth[iy[inside], ix[inside]]
    on = d > 0
    rel = np.abs(d[on] - z[inside][on]) / z[inside][on]
    # pixels hidden in dst (occluded) have a much nearer surface there: drop them
    visible = rel[d[on] >= z[inside][on] * 0.97]
    return visible, on.mean()


@pytest.mark.parametrize("pair", [("full_000", "full_001"), ("full_003", "full_004"),
                                  ("full_000", "upper_000"), ("upper_005", "face_005"),
                                  ("full_006", "full_007")])
def test_depth_reprojects_across_views(rendered, pair):
    for scan_dir in list_scans(rendered):
        scan = load_scan(scan_dir)
        rel, landed = reprojection_errors(scan, *pair)
        assert landed > 0.5, f"{scan.scan_id} {pair}: only {landed:.0%} of points land on the other view"
        assert len(rel) > 100
        assert np.median(rel) < 0.01, f"{scan.scan_id} {pair}: median relative error {np.median(rel):.4f}"


def test_mask_equals_depth_and_points_inside_cube(rendered):
    for scan_dir in list_scans(rendered):
        scan = load_scan(scan_dir)
        for view in scan.view_names:
            alpha, depth = scan.read(view, "alpha"), scan.read(view, "depth")
            assert set(np.unique(alpha)) <= {0, 255}
            assert np.array_equal(alpha > 0, depth > 0), view
            pts = world_points(scan, view)
            pts = pts[np.isfinite(pts[..., 0])]
            assert np.abs(pts).max() <= 1.0 + 2e-3, (view, np.abs(pts).max())


def test_full_body_views_never_touch_the_border(rendered):
    for scan_dir in list_scans(rendered):
        scan = load_scan(scan_dir)
        for cam in scan.cameras:
            if cam.tier != "full":
                continue
            a = scan.read(cam.name, "alpha") > 0
            border = np.concatenate([a[:2].ravel(), a[-2:].ravel(), a[:, :2].ravel(), a[:, -2:].ravel()])
            assert not border.any(), f"{scan.scan_id} {cam.name} touches the border"
            assert a.mean() > 0.02  # and the subject is actually in view


def depth_normals(scan, view):
    """World normals from finite differences of the back-projected depth map."""
    pts = world_points(scan, view)
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]
    dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = np.cross(dy, dx)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    cam = scan.camera(view)
    to_cam = geometry.camera_center(cam.w2c) - pts[1:-1, 1:-1]
    n *= np.sign(np.sum(n * to_cam, -1, keepdims=True))
    return n


def test_scan_normals_agree_with_depth_normals(rendered):
    for scan_dir in list_scans(rendered):
        scan = load_scan(scan_dir)
        for view in ("full_000", "upper_002", "face_004"):
            nd = depth_normals(scan, view)
            ns = scan.read(view, "normal")[1:-1, 1:-1]
            depth = scan.read(view, "depth")
            # interior pixels only: all 4 neighbours on the surface, no depth jump
            c = depth[1:-1, 1:-1]
            ok = np.isfinite(nd).all(-1) & (c > 0)
            for nb in (depth[:-2, 1:-1], depth[2:, 1:-1], depth[1:-1, :-2], depth[1:-1, 2:]):
                ok &= (nb > 0) & (np.abs(nb - c) < 0.02 * c)
            cos = np.clip(np.sum(nd[ok] * ns[ok], -1), -1, 1)
            angle = np.degrees(np.arccos(cos))
            assert np.median(angle) < 8.0, f"{scan.scan_id} {view}: median {np.median(angle):.1f}°"
            assert np.allclose(np.linalg.norm(ns[ok], axis=-1), 1, atol=1e-3)


def test_body_used_as_its_own_scan(body_as_scan):
    for scan_dir in body_as_scan:
        check_body_as_scan(load_scan(scan_dir))


def check_body_as_scan(scan):
    assert scan.meta["body"]["scan_to_body"]["median"] < 1e-3
    for view in scan.view_names:
        m_scan = scan.read(view, "alpha") > 0
        m_body = scan.read(view, "body_depth") > 0
        iou = (m_scan & m_body).sum() / (m_scan | m_body).sum()
        assert iou > 0.98, (view, iou)
        both = m_scan & m_body
        cos = np.sum(scan.read(view, "normal")[both] * scan.read(view, "body_normal")[both], -1)
        assert np.median(cos) > 0.9999, view
        assert np.array_equal(scan.read(view, "parts") != 255, m_body)


def test_part_map_left_right_follows_the_subject(rendered):
    """Front view (azimuth 0, camera on the subject's +z side): the subject's left hand is at
    +x, i.e. on the right half of the image; from the back it is on the left half."""
    scan = load_scan(next(iter(list_scans(rendered))))
    for view, left_on_right in (("full_000", True), ("full_006", False)):
        parts = scan.read(view, "parts")
        cols_left = np.nonzero(parts == CLASS_ID["Left_Hand"])[1]
        cols_right = np.nonzero(parts == CLASS_ID["Right_Hand"])[1]
        assert len(cols_left) and len(cols_right)
        assert (cols_left.mean() > cols_right.mean()) == left_on_right


def test_texture_and_vertex_colours_agree(tmp_path):
    """The same synthetic human as textured OBJ and as coloured PLY renders the same albedo
    (catches flipped or shifted UVs)."""
    from hcdata.render import render_scan
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.synth import make_human, write_human

    h = make_human(7, template="smplx_neutral")
    write_human(tmp_path / "scans", "tex", h, textured=True)
    write_human(tmp_path / "scans", "ply", h, textured=False)
    srcs = {s.scan_id: s for s in discover_scans(tmp_path / "scans")}
    with FaceIdRenderer(128, 128) as r:
        for sid in ("tex", "ply"):
            render_scan(srcs[sid], tmp_path / "out", RenderOptions(rig=small_rig(), passes=("rgb", "alpha", "depth")), r)
    a, b = load_scan(tmp_path / "out/tex"), load_scan(tmp_path / "out/ply")
    for view in ("full_000", "upper_003", "face_006"):
        fg = (a.read(view, "alpha") > 0) & (b.read(view, "alpha") > 0)
        diff = np.abs(a.read(view, "rgb")[fg].astype(int) - b.read(view, "rgb")[fg].astype(int))
        assert np.median(diff) < 10, (view, np.median(diff))


def _make_bad(scans, kind, good_ply):
    d = scans / kind
    d.mkdir()
    if kind == "empty":
        (d / "empty.ply").write_bytes(b"")
    elif kind == "nan":
        (d / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    elif kind == "unreadable":
        (d / "unreadable.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n\x00\xff garbage")
    elif kind == "missing_texture":
        (d / "missing_texture.obj").write_text("mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                               "vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
        (d / "m.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd gone.png\n")
    elif kind == "wrong_body":
        shutil.copy(good_ply, d / "wrong_body.ply")
        (d / "body.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return d


BAD_KINDS = {"empty": "empty", "nan": "nan", "unreadable": "unreadable",
             "missing_texture": "gone.png", "wrong_body": "3 vertices"}


@pytest.mark.parametrize("kind", list(BAD_KINDS))
def test_each_bad_scan_gets_one_clear_line(sample_scans, tmp_path, kind):
    scans = tmp_path / "scans"
    shutil.copytree(sample_scans / "synth_000_000", scans / "good")
    (scans / "good" / "synth_000_000.ply").rename(scans / "good" / "good.ply")
    _make_bad(scans, kind, scans / "good" / "good.ply")
    out = tmp_path / "out"
    results = {r.scan_id: r for r in render_all(discover_scans(scans), out, RenderOptions(rig=small_rig(64)))}
    assert results["good"].status == "rendered"
    bad = results[kind]
    assert bad.status == "failed" and bad.reason and "\n" not in bad.reason
    assert BAD_KINDS[kind] in bad.reason.lower() or BAD_KINDS[kind] in bad.reason, bad.reason
    assert kind in bad.reason  # names the file
    assert not (out / kind).exists()
    failures = json.loads((out / "failures.json").read_text())
    assert [f["scan_id"] for f in failures] == [kind]
    assert [p.name for p in list_scans(out)] == ["good"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_resume_skip_force_and_failed_rerender_keeps_old_output(sample_scans, tmp_path):
    scans = tmp_path / "scans"
    shutil.copytree(sample_scans / "synth_000_000", scans / "good")
    (scans / "good" / "synth_000_000.ply").rename(scans / "good" / "good.ply")
    out = tmp_path / "out"
    opts = RenderOptions(rig=small_rig(64))
    (out / ".tmp-good-99999" / "rgb").mkdir(parents=True)  # left by a killed run
    assert render_all(discover_scans(scans), out, opts)[0].status == "rendered"
    assert not (out / ".tmp-good-99999").exists()
    assert render_all(discover_scans(scans), out, opts)[0].status == "skipped"
    before = (out / "good" / "meta.json").read_bytes()
    assert render_all(discover_scans(scans), out, opts, force=True)[0].status == "rendered"
    # a forced re-render that fails leaves the previous output untouched
    before = (out / "good" / "meta.json").read_bytes()
    (scans / "good" / "good.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\ngarbage")
    forced = render_all(discover_scans(scans), out, opts, force=True)
    assert forced[0].status == "failed"
    assert (out / "good" / "meta.json").read_bytes() == before
    load_scan(out / "good").read("full_000", "rgb")


def test_part_split_is_a_partition(sample_scans):
    srcs = discover_scans(sample_scans)
    parts = [select_part(srcs, (i, 2)) for i in range(2)]
    ids = [s.scan_id for p in parts for s in p]
    assert sorted(ids) == sorted(s.scan_id for s in srcs) and len(set(ids)) == len(ids)
    assert [s.scan_id for s in select_part(srcs, (1, 2))] == [s.scan_id for s in parts[1]]
    with pytest.raises(ValueError):
        select_part(srcs, (2, 2))


def test_two_workers_write_identical_files(sample_scans, rendered, tmp_path):
    opts = RenderOptions(rig=small_rig(), lit=True)
    results = render_all(discover_scans(sample_scans), tmp_path, opts, workers=2)
    assert all(r.status == "rendered" for r in results)
    for scan_dir in list_scans(rendered):
        other = tmp_path / scan_dir.name
        for view in ("full_000", "face_007"):
            for p in load_scan(scan_dir).passes:
                assert fmt.pass_path(scan_dir, p, view).read_bytes() == fmt.pass_path(other, p, view).read_bytes()


def test_renders_api_and_no_body(sample_scans, tmp_path):
    out = tmp_path / "nobody"
    render_all(discover_scans(sample_scans)[:1], out, RenderOptions(rig=small_rig(64), no_body=True))
    scan = load_scan(list_scans(out)[0])
    assert scan.body is None and scan.meta["body"] is None
    assert "parts" not in scan.passes and "body_normal" not in scan.passes
    assert scan.views["full_000"]["depth"].dtype == np.float32
    assert set(scan.views["face_000"]) == set(scan.passes)
    with pytest.raises(KeyError):
        scan.read("full_000", "parts")
    with pytest.raises(KeyError):
        scan.camera("nope")
