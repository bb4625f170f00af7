"""Scan inputs that used to pass silently or fail with another library's text (issue 13): a
corrupt or truncated texture, an OBJ with one Latin-1 byte, bad SMPL parameters."""
import numpy as np
import pytest

from hcdata.scans import ScanError, load_scan_mesh

from conftest import TEST_BODY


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
