"""Scan inputs that used to pass silently or fail with another library's text (issue 13): a
corrupt or truncated texture, an OBJ with one Latin-1 byte, bad SMPL parameters."""
import numpy as np
import pytest

from hcdata.scans import ScanError, load_scan_mesh


def _textured_obj(d, png_bytes: bytes, comment: bytes = b"# scan\n"):
    d.mkdir(parents=True, exist_ok=True)
    (d / "t.obj").write_bytes(comment + b"mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                              b"vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    (d / "m.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd tex.png\n")
    (d / "tex.png").write_bytes(png_bytes)
    return d / "t.obj"


def _png(colour=(200, 30, 40)) -> bytes:
    import cv2
    img = np.zeros((16, 16, 3), np.uint8)
    img[:] = colour[::-1]
    img[::2, ::2] = (7, 99, 13)  # not constant: a truncated file cannot decode by luck
    return cv2.imencode(".png", img)[1].tobytes()


def test_good_texture_loads(tmp_path):
    m = load_scan_mesh(_textured_obj(tmp_path / "ok", _png()))
    assert m.textured and m.texture.shape == (16, 16, 3)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_texture_is_one_line_naming_the_file(tmp_path, damage):
    good = _png()
    data = good[: len(good) // 2] if damage == "truncated" else b"\x89PNG\r\n\x1a\n" + b"\x00" * 64
    obj = _textured_obj(tmp_path / damage, data)
    with pytest.raises(ScanError) as e:
        load_scan_mesh(obj)
    msg = str(e.value)
    assert "tex.png" in msg and "corrupt or truncated" in msg and str(obj) in msg and "\n" not in msg


def test_latin1_obj_is_read(tmp_path):
    obj = _textured_obj(tmp_path / "l1", _png(), comment="# scanné à Zürich\n".encode("latin-1"))
    with pytest.raises(UnicodeDecodeError):
        obj.read_bytes().decode("utf-8")
    m = load_scan_mesh(obj)
    assert m.textured and len(m.faces) == 1
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])


GOOD = {"betas": np.zeros((1, 10)), "global_orient": np.zeros((1, 3)), "body_pose": np.zeros((1, 69)),
        "transl": np.zeros(3), "scale": np.array([1.0])}


@pytest.mark.parametrize("key,value,expect", [
    ("scale", np.array([0.0]), "scale must be > 0"),
    ("scale", np.array([-2.0]), "scale must be > 0"),
    ("global_orient", np.array([0.3]), "global_orient has 1 values, expected 3"),
    ("body_pose", [[0.0] * 3, [0.0] * 2], "body_pose is not a numeric array"),
    ("body_pose", np.zeros(60), "body_pose has 60 values, expected 63 or 69"),
    ("betas", np.full(10, 5000.0), "betas reach 5000 standard deviations"),
    ("betas", np.zeros(5000), "betas has 5000 values, expected 1..300"),
    ("transl", np.array([0.0, np.nan, 0.0]), "transl holds NaN/Inf"),
])
def test_bad_smpl_params_name_the_file_and_the_parameter(tmp_path, key, value, expect):
    import json

    from hcdata.body import BodyError
    from hcdata.body.model import load_params
    good = tmp_path / "good.json"
    good.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in GOOD.items()}))
    assert set(load_params(good)) == set(GOOD)
    bad = tmp_path / "fit.json"
    raw = {k: np.asarray(v).tolist() for k, v in GOOD.items()}
    raw[key] = value if isinstance(value, list) else np.asarray(value).tolist()
    bad.write_text(json.dumps(raw))
    with pytest.raises(BodyError) as e:
        load_params(bad)
    assert str(bad) in str(e.value) and expect in str(e.value) and "\n" not in str(e.value), str(e.value)
