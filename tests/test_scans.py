"""Scan discovery (THuman / 2K2K / generic layouts) and scan loading with validation."""
from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from hcdata.scans import ScanError, discover_scans, load_scan_mesh

BODY = Path(__file__).resolve().parent / "data" / "body"  # CC BY 4.0, see its README.md
MAN = BODY / "human_man.obj"


@pytest.fixture(scope="module")
def man() -> trimesh.Trimesh:
    return trimesh.load(MAN, process=False)


def _texture(h=64, w=96) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 77)], -1).astype(np.uint8)


def write_textured_obj(mesh: trimesh.Trimesh, folder: Path, stem: str, tex: np.ndarray | None = None) -> Path:
    """OBJ + mtl (with THuman's Ks line) + jpeg texture, uv = planar projection."""
    folder.mkdir(parents=True, exist_ok=True)
    tex = _texture() if tex is None else tex
    v = mesh.vertices
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    Image.fromarray(tex).save(folder / "material0.png")
    (folder / "material0.mtl").write_text(
        "newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0.4 0.4 0.4\nNs 10\nmap_Kd material0.png\n")
    lines = ["mtllib material0.mtl", "usemtl material0"]
    lines += [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in mesh.faces + 1]
    p = folder / f"{stem}.obj"
    p.write_text("\n".join(lines) + "\n")
    return p


def write_color_ply(mesh: trimesh.Trimesh, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    col = np.zeros((len(mesh.vertices), 4), np.uint8)
    col[:, 0] = 200
    col[:, 1] = (mesh.vertices[:, 1] / mesh.vertices[:, 1].max() * 255).astype(np.uint8)
    col[:, 3] = 255
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=col, process=False)
    m.export(path)
    return path


def write_glb(mesh: trimesh.Trimesh, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    v = mesh.vertices
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(_texture()),
                                              baseColorFactor=[1.0, 1.0, 1.0, 1.0])
    m = trimesh.Trimesh(v, mesh.faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=mat),
                        process=False)
    # Two geometries in a scene: the loader must concatenate them with their own visuals.
    m2 = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    m2.apply_translation((0, 2.0, 0))
    m2.visual = trimesh.visual.ColorVisuals(m2, face_colors=(10, 200, 30, 255))
    scene = trimesh.Scene([m, m2])
    path.write_bytes(scene.export(file_type="glb"))
    return path


# ----------------------------------------------------------------------------- loading

def test_textured_obj_albedo(tmp_path, man):
    p = write_textured_obj(man, tmp_path / "s", "s")
    s = load_scan_mesh(p)
    assert s.textured and s.vertex_colors is None
    assert s.texture.shape == (64, 96, 3) and s.texture.dtype == np.uint8
    np.testing.assert_array_equal(s.texture, _texture())  # Kd/Ks did not tint the albedo
    assert s.uv.shape == (len(s.vertices), 2)
    assert s.faces.max() < len(s.vertices)
    # Per-vertex lookup agrees with the planar mapping: the highest vertex samples the top row.
    top = np.argmax(s.vertices[:, 1])
    row = int((1 - s.uv[top, 1]) * 64)
    assert row <= 1
    assert not s.warnings


def test_ply_vertex_colors(tmp_path, man):
    s = load_scan_mesh(write_color_ply(man, tmp_path / "a.ply"))
    assert s.texture is None and s.vertex_colors.shape == (6890, 3)
    assert (s.vertex_colors[:, 0] == 200).all()
    assert s.vertex_colors[:, 1].max() >= 250


def test_glb_scene_concatenated_with_atlas(tmp_path, man):
    s = load_scan_mesh(write_glb(man, tmp_path / "a.glb"))
    assert len(s.vertices) == 6890 + 24 or len(s.vertices) >= 6890 + 8
    assert s.textured and s.uv.shape == (len(s.vertices), 2)
    # The box's solid colour lives in the atlas: sample its uv.
    H, W = s.texture.shape[:2]
    box = s.vertices[:, 1] > 1.9
    u, v = s.uv[box][0]
    texel = s.texture[min(int((1 - v) * H), H - 1), min(int(u * W), W - 1)]
    np.testing.assert_array_equal(texel, (10, 200, 30))
    assert (s.uv >= 0).all() and (s.uv <= 1).all()


def test_no_colour_gets_grey_and_warning(tmp_path, man):
    p = tmp_path / "plain.off"
    trimesh.Trimesh(man.vertices, man.faces, process=False).export(p)
    s = load_scan_mesh(p)
    assert s.vertex_colors is not None and (s.vertex_colors == 180).all()
    assert any("grey" in w for w in s.warnings)


def _assert_one_line(e: ScanError, path: Path, word: str):
    msg = str(e)
    assert "\n" not in msg and str(path) in msg and word in msg.lower(), msg


def test_missing_file(tmp_path):
    with pytest.raises(ScanError) as e:
        load_scan_mesh(tmp_path / "nope.obj")
    _assert_one_line(e.value, tmp_path / "nope.obj", "not found")


def test_empty_mesh_file(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("# nothing here\n")
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "empty")


def test_random_bytes_are_not_an_empty_mesh(tmp_path):
    """Issue 27: random bytes named mesh.obj were reported as an "empty mesh"."""
    import numpy as np

    p = tmp_path / "mesh.obj"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "not a readable obj mesh: 4096 bytes of binary data")
    assert "empty" not in str(e.value)
    p.write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n")  # vertices, no faces: that one is empty
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "empty mesh: 3 vertices and no faces")


def test_unreadable_file(tmp_path):
    p = tmp_path / "junk.glb"
    p.write_bytes(b"\x00\x01 definitely not a glb \xff" * 10)
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "")


def test_nan_vertices(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 1 1\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "nan")


def test_missing_texture_is_an_error(tmp_path, man):
    p = write_textured_obj(man, tmp_path / "s", "s")
    (tmp_path / "s" / "material0.png").unlink()
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "material0.png")


def test_missing_mtl_is_an_error(tmp_path, man):
    p = write_textured_obj(man, tmp_path / "s", "s")
    (tmp_path / "s" / "material0.mtl").unlink()
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "material0.mtl")


def test_zero_extent(tmp_path):
    p = tmp_path / "point.obj"
    p.write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    with pytest.raises(ScanError) as e:
        load_scan_mesh(p)
    _assert_one_line(e.value, p, "degenerate")


# ----------------------------------------------------------------------------- discovery

def _smplx_param_pkl(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump({"betas": np.zeros((1, 10), np.float32)}, f)


def test_discover_thuman(tmp_path, man):
    root = tmp_path / "THuman2.1"
    for sid in ("0002", "0001"):
        write_textured_obj(man, root / "model" / sid, sid)
    _smplx_param_pkl(root / "smplx" / "0001" / "smplx_param.pkl")
    found = discover_scans(root)
    assert [s.scan_id for s in found] == ["0001", "0002"]
    assert all(s.layout == "thuman" and s.error is None for s in found)
    assert found[0].body_path == root / "smplx" / "0001" / "smplx_param.pkl"
    assert found[0].body_kind_hint == "smplx"
    assert found[1].body_path is None
    # The `model` folder itself as the scans dir, smplx beside it.
    again = discover_scans(root / "model")
    assert [(s.scan_id, s.layout, s.body_path) for s in again] == [
        (s.scan_id, s.layout, s.body_path) for s in found]
    # An explicit body_dir wins.
    other = tmp_path / "fits"
    _smplx_param_pkl(other / "0002" / "smplx_param.pkl")
    withdir = discover_scans(root, body_dir=other)
    assert withdir[1].body_path == other / "0002" / "smplx_param.pkl" and withdir[0].body_path is None
    assert load_scan_mesh(found[0].mesh_path).textured


def test_discover_2k2k(tmp_path, man):
    root = tmp_path / "2K2K" / "data"
    write_color_ply(man, root / "00003" / "00003.ply")
    (root / "00003" / "00003.json").write_text('{"betas": [[0,0,0,0,0,0,0,0,0,0]]}')
    write_color_ply(man, root / "00001" / "00001.ply")
    par = tmp_path / "2K2K" / "smplx" / "00001"
    par.mkdir(parents=True)
    (par / "00001.json").write_text("{}")
    found = discover_scans(root)
    assert [(s.scan_id, s.layout, s.body_kind_hint) for s in found] == [
        ("00001", "2k2k", "smplx"), ("00003", "2k2k", "smplx")]
    assert found[0].body_path == par / "00001.json"
    assert found[1].body_path == root / "00003" / "00003.json"


def test_discover_generic(tmp_path, man):
    root = tmp_path / "scans"
    write_glb(man, root / "b" / "scan.glb")
    write_color_ply(man, root / "a" / "whatever.ply")
    shutil.copy(MAN, root / "a" / "smpl_fit.obj")  # body mesh by name, not a second scan
    write_textured_obj(man, root / "c", "mesh")
    (root / "c" / "smplx_params.npz").write_bytes(b"")  # body params by extension
    (root / "d").mkdir()
    trimesh.creation.box().export(root / "d" / "one.stl")
    trimesh.creation.box().export(root / "d" / "two.off")
    (root / ".hidden").mkdir()
    found = {s.scan_id: s for s in discover_scans(root)}
    assert list(found) == ["a", "b", "c", "d"]
    assert found["a"].mesh_path.name == "whatever.ply"
    assert (found["a"].body_path.name, found["a"].body_kind_hint) == ("smpl_fit.obj", "mesh")
    assert found["b"].body_path is None and found["b"].error is None
    assert (found["c"].body_path.name, found["c"].body_kind_hint) == ("smplx_params.npz", "smplx")
    # Ambiguity is an error for that scan only.
    assert found["d"].error and "ambiguous" in found["d"].error and "one.stl" in found["d"].error
    with pytest.raises(ScanError):
        found["d"].check()
    assert all(found[k].error is None for k in "abc")
    for k in "abc":
        assert len(load_scan_mesh(found[k].mesh_path).vertices) >= 6890


def test_discover_missing_root(tmp_path):
    with pytest.raises(ScanError):
        discover_scans(tmp_path / "nothing")


def test_a_side_json_that_is_not_named_like_a_fit_is_not_a_body(tmp_path):
    """A scan folder with its mesh and a labels.json / metadata.json: no body (those are not
    SMPL-X params); a file named like a fit still is one."""
    d = tmp_path / "s1"
    d.mkdir()
    (d / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (d / "labels.json").write_text("{}")
    (s,) = discover_scans(tmp_path)
    assert s.error is None and s.body_path is None
    (d / "smplx_param.json").write_text("{}")
    (s,) = discover_scans(tmp_path)
    assert s.error is None and s.body_path == d / "smplx_param.json"


def test_a_scan_made_of_symlinks_keeps_its_texture(man, tmp_path):
    """Dataset folders are often assembled from symlinks; the texture must still load (trimesh 5
    refuses assets whose resolved path leaves the folder), while an mtl naming ../ stays refused."""
    src = write_textured_obj(man, tmp_path / "store" / "s1", "s1")
    linked = tmp_path / "scans" / "s1"
    linked.mkdir(parents=True)
    for f in src.parent.iterdir():
        (linked / f.name).symlink_to(f)
    direct, via_links = load_scan_mesh(src), load_scan_mesh(linked / "s1.obj")
    assert direct.texture is not None and direct.texture.shape == (64, 96, 3)
    np.testing.assert_array_equal(via_links.texture, direct.texture)

    from hcdata.scans.mesh import _ScanFolderResolver

    with pytest.raises(ValueError):
        _ScanFolderResolver(linked / "s1.obj").absolute("../../store/s1/material0.png")
