"""The gt_labels pass equals the scan's own labels rendered by a second, independent method:
a float64 Möller–Trumbore ray caster over the mesh file (parsed here, not by hcdata), with the
per-vertex -> per-face rule of docs/format.md written out again here."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hcdata import format as fmt
from hcdata.renders import list_scans, load_scan
from hcdata.scans import ScanError

from conftest import small_rig

VIEWS = ("full_000", "full_004", "upper_002", "face_007")


def _read_mesh(path):
    """Vertices and faces in file order (OBJ parsed by hand; PLY keeps order in trimesh)."""
    if path.suffix == ".obj":
        v, f = [], []
        for ln in path.read_text().splitlines():
            if ln.startswith("v "):
                v.append([float(x) for x in ln.split()[1:4]])
            elif ln.startswith("f "):
                f.append([int(t.split("/")[0]) - 1 for t in ln.split()[1:4]])
        return np.array(v), np.array(f)
    import trimesh

    m = trimesh.load(path, process=False)
    return np.asarray(m.vertices, float), np.asarray(m.faces)


def _face_rule(vl, faces):
    """docs/format.md: the label two or three corners share, else the first corner's."""
    a, b, c = vl[faces[:, 0]], vl[faces[:, 1]], vl[faces[:, 2]]
    return np.where((a == b) | (a == c), a, np.where(b == c, b, a))


def raycast_face_ids(V, F, K, w2c, h, w):
    """Nearest triangle hit by the ray through each pixel centre (-1 = none), float64."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    origin = -R.T @ t
    cam = V @ R.T + t
    assert (cam[:, 2] > 0).all()
    uv = (cam @ K.T)[:, :2] / (cam @ K.T)[:, 2:3]
    tuv = uv[F]
    lo = np.clip(np.ceil(tuv.min(1) - 0.5), 0, [w, h]).astype(int)
    hi = np.clip(np.floor(tuv.max(1) - 0.5), -1, [w - 1, h - 1]).astype(int)
    nx, ny = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    n = nx * ny
    tri = np.repeat(np.arange(len(F)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    px = lo[tri, 0] + k % nx[tri]
    py = lo[tri, 1] + k // nx[tri]
    d = np.stack([px + 0.5, py + 0.5, np.ones_like(px, float)], 1) @ np.linalg.inv(K).T @ R
    p0, p1, p2 = V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(d, e2)
    det = (e1 * pv).sum(1)
    ok = np.abs(det) > 1e-15
    inv = 1.0 / np.where(ok, det, 1.0)
    s = origin - p0
    bu = (s * pv).sum(1) * inv
    qv = np.cross(s, e1)
    bv = (d * qv).sum(1) * inv
    tt = (e2 * qv).sum(1) * inv
    hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (tt > 0)
    pix, tt, tri = (py * w + px)[hit], tt[hit], tri[hit]
    order = np.lexsort((tt, pix))
    pix, tri = pix[order], tri[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    out = np.full(h * w, -1)
    out[pix[first]] = tri[first]
    return out.reshape(h, w)


def _interior(img, fg):
    """Pixels whose 3×3 neighbourhood is on the surface and holds one value."""
    from scipy.ndimage import maximum_filter, minimum_filter

    same = maximum_filter(img, 3, mode="nearest") == minimum_filter(img, 3, mode="nearest")
    return same & minimum_filter(fg.astype(np.uint8), 3, mode="constant") .astype(bool)


def test_gt_labels_equal_independent_raycast(rendered):
    scans = list_scans(rendered)
    assert {d.name for d in scans} >= {"synth_000_000", "synth_000_002"}  # PLY and textured OBJ
    for d in scans:
        scan = load_scan(d)
        assert "gt_labels" in scan.passes and "prior" in scan.passes
        mesh_path = Path(scan.meta["source"]["mesh"])
        V, F = _read_mesh(mesh_path)
        V = V @ scan.normalization.matrix[:3, :3].T + scan.normalization.matrix[:3, 3]
        gt_face = _face_rule(np.load(mesh_path.with_name("gt_parts.npy")), F)
        for view in VIEWS:
            cam = scan.camera(view)
            ids = raycast_face_ids(V, F, cam.K, cam.w2c, cam.height, cam.width)
            expect = np.where(ids >= 0, gt_face[np.maximum(ids, 0)], 0).astype(np.uint8)
            got = scan.read(view, "gt_labels")
            inner = _interior(expect, ids >= 0)
            assert inner.sum() > 0.4 * (ids >= 0).sum(), (d.name, view)
            bad = inner & (got != expect)
            assert not bad.any(), (d.name, view, int(bad.sum()), int(inner.sum()))
            # and everywhere else nearly so (edge pixels may pick the neighbouring triangle)
            assert (got == expect).mean() > 0.98, (d.name, view)
            assert ((got > 0) == (scan.read(view, "alpha") > 0)).all()


def test_gt_and_prior_passes_in_shards(rendered, tmp_path):
    from hcdata.shards.pack import pack
    from hcdata.shards.reader import open_shards

    src = tmp_path / "r"
    shutil.copytree(list_scans(rendered)[0], src / list_scans(rendered)[0].name)
    out = tmp_path / "shards"
    pack(src, out, progress=False)
    ss = open_shards(out)
    sid = ss.scans()[0]
    assert {"gt_labels", "prior"} <= set(ss.passes(sid))
    scan = load_scan(src / sid)
    got = ss.read(sid, views=[0], passes=["gt_labels"])["gt_labels"][0]
    assert np.array_equal(got, scan.read(scan.view_names[0], "gt_labels"))


def test_bad_gt_file_one_line_error(tmp_path):
    from hcdata.render.gt_labels import find_gt_file, load_face_labels

    import trimesh

    mesh = tmp_path / "a.ply"
    V, F = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]])
    mesh.write_bytes(trimesh.Trimesh(V, F, process=False).export(file_type="ply"))
    np.save(tmp_path / "gt_parts.npy", np.zeros(7, np.uint8))
    with pytest.raises(ScanError, match="gt_parts.npy.*7 labels"):
        load_face_labels(find_gt_file(mesh), mesh, V, F)
    np.save(tmp_path / "gt_parts.npy", np.array([0, 1, 40, 2], np.uint8))
    with pytest.raises(ScanError, match="outside"):
        load_face_labels(find_gt_file(mesh), mesh, V, F)
    np.save(tmp_path / "a.labels.npy", np.zeros(2, np.uint8))
    with pytest.raises(ScanError, match="ambiguous"):
        find_gt_file(mesh)
    (tmp_path / "gt_parts.npy").unlink()
    assert np.array_equal(load_face_labels(find_gt_file(mesh), mesh, V, F), [0, 0])  # per face
    # per vertex: the shared label wins; all three different -> the first corner's
    np.save(tmp_path / "a.labels.npy", np.array([3, 5, 5, 7], np.uint8))
    assert np.array_equal(load_face_labels(tmp_path / "a.labels.npy", mesh, V, F), [5, 3])


def test_no_body_has_no_prior(sample_scans, tmp_path):
    from hcdata.render import RenderOptions, render_all
    from hcdata.scans import discover_scans

    render_all(discover_scans(sample_scans)[:1], tmp_path, RenderOptions(rig=small_rig(32), no_body=True))
    scan = load_scan(list_scans(tmp_path)[0])
    assert "prior" not in scan.passes and "gt_labels" in scan.passes
    assert not fmt.pass_path(scan.path, "prior", "full_000").exists()


def test_per_triangle_labels_follow_the_obj_f_lines_across_materials(tmp_path):
    """A multi-material OBJ is regrouped by material when loaded; per-triangle labels given in
    the order of its ``f`` lines must still land on their triangles. Each material block here is
    a quad strip at its own height, labelled by that height (the independent rule), with the
    materials interleaved and one quad fanned into two triangles."""
    from hcdata.render.gt_labels import load_face_labels
    from hcdata.scans.mesh import load_scan_mesh

    (tmp_path / "m.mtl").write_text("newmtl A\nKd 1 0 0\nnewmtl B\nKd 0 0 1\n")
    lines, labels, nv = ["mtllib m.mtl"], [], 0
    for block, mat in enumerate("ABAB"):
        y = float(block)
        lines += [f"v 0 {y} 0", f"v 1 {y} 0", f"v 1 {y + 0.5} 0", f"v 0 {y + 0.5} 0", f"v 2 {y} 0"]
        lines += [f"usemtl {mat}", f"f {nv + 1} {nv + 2} {nv + 3} {nv + 4}", f"f {nv + 2} {nv + 5} {nv + 3}"]
        labels += [block + 1] * 3  # the quad is two triangles, then one triangle
        nv += 5
    mesh = tmp_path / "m.obj"
    mesh.write_text("\n".join(lines) + "\n")
    gt = tmp_path / "m.labels.npy"
    np.save(gt, np.array(labels, np.uint8))

    loaded = load_scan_mesh(mesh)
    got = load_face_labels(gt, mesh, loaded.vertices, loaded.faces)
    block_of_face = np.floor(loaded.vertices[loaded.faces][:, :, 1].min(axis=1)).astype(int) + 1
    assert len(got) == 12
    np.testing.assert_array_equal(got, block_of_face)
