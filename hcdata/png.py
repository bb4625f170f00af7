"""Lossless PNG encoding of the stored passes, fast (used by hcdata.format.write_png).

A plain PNG (8 or 16 bits, grey or RGB — what the renders format stores —, no interlace): every row "up"-filtered in numpy
(the byte difference to the row above, which turns the flat backgrounds and smooth gradients
of the passes into runs of zeros) and the image data deflated by ISA-L's igzip at level 1
(python-isal), which measured 4–5× faster than zlib level 1 inside OpenCV's encoder at about
the same size on the body passes (docs/ingest.md "Speed"). Any PNG reader decodes it (tests:
cv2 round trips bit for bit). Without python-isal installed, the standard zlib deflates.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

try:
    from isal import isal_zlib as _deflate
except ImportError:  # pragma: no cover - isal is a core dependency; zlib is the same format
    _deflate = zlib

LEVEL = 1
_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPE = {1: 0, 3: 2}  # channels -> PNG colour type: grey, RGB


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def encode_png(img: np.ndarray) -> bytes:
    """H×W or H×W×C (C = 1 or 3, RGB order) uint8 / uint16 array -> PNG bytes."""
    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"cannot write a {img.dtype} array of shape {img.shape} as PNG")
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels not in _COLOUR_TYPE:
        raise ValueError(f"cannot write {channels} channels as PNG")
    data = img.astype(">u2") if img.dtype == np.uint16 else np.ascontiguousarray(img)  # PNG is big-endian
    rows = data.view(np.uint8).reshape(h, -1)
    raw = np.empty((h, rows.shape[1] + 1), np.uint8)
    raw[:, 0] = 2  # filter type "up" on every row (row 0: the row above counts as zeros)
    raw[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=raw[1:, 1:])  # modulo 256, as the filter defines
    header = struct.pack(">IIBBBBB", w, h, 8 * img.dtype.itemsize, _COLOUR_TYPE[channels], 0, 0, 0)
    return b"".join([_SIGNATURE, _chunk(b"IHDR", header), _chunk(b"IDAT", _deflate.compress(raw, LEVEL)),
                     _chunk(b"IEND", b"")])
