"""hcdata.png: every stored dtype / channel count decodes bit for bit in two independent readers."""
import io

import cv2
import numpy as np
import pytest
from PIL import Image

from hcdata import format as fmt
from hcdata.png import encode_png


def samples():
    rng = np.random.default_rng(5)
    yield "noise u8 grey", rng.integers(0, 256, (17, 23), dtype=np.uint8)
    yield "noise u16 grey", rng.integers(0, 65536, (9, 31), dtype=np.uint16)
    yield "noise u8 rgb", rng.integers(0, 256, (13, 7, 3), dtype=np.uint8)
    yield "noise u16 rgb", rng.integers(0, 65536, (6, 11, 3), dtype=np.uint16)
    yield "one pixel", np.array([[65535]], np.uint16)
    yield "one channel axis", rng.integers(0, 256, (4, 6, 1), dtype=np.uint8)
    # what the passes look like: a flat background (32768 normals) and smooth gradients
    y, x = np.mgrid[0:64, 0:48]
    n = np.full((64, 48, 3), 32768, np.uint16)
    n[10:50, 5:40] = np.stack([x * 900, y * 700 + 3, 65535 - x * y], -1)[10:50, 5:40].astype(np.uint16)
    yield "normal-like", n


@pytest.mark.parametrize("name,img", list(samples()))
def test_png_round_trips_bit_exact(name, img, tmp_path):
    data = encode_png(img)
    expect = img[..., 0] if img.ndim == 3 and img.shape[2] == 1 else img
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if back.ndim == 3:  # OpenCV reads BGR
        back = back[..., ::-1]
    assert back.dtype == img.dtype and np.array_equal(back, expect), name
    if img.dtype == np.uint8 or img.ndim == 2:  # PIL has no 16-bit RGB mode
        pil = np.asarray(Image.open(io.BytesIO(data)))
        assert np.array_equal(pil.astype(img.dtype), expect), name
    fmt.write_png(tmp_path / "x.png", img)  # and through the format's writer and reader
    assert np.array_equal(fmt.read_png(tmp_path / "x.png"), expect)


def test_png_refuses_other_dtypes(tmp_path):
    for bad in (np.zeros((4, 4), np.float32), np.zeros((4, 4), bool), np.zeros((4, 4, 4), np.uint8),
                np.zeros((0, 4), np.uint8)):
        with pytest.raises(fmt.FormatError, match="x.png"):
            fmt.write_png(tmp_path / "x.png", bad)
    assert not (tmp_path / "x.png").exists()
