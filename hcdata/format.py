"""The renders format: folder layout, pass encodings, atomic writes.

This module and docs/format.md are the one contract between the writers (render, ingest, annotate)
and the readers (renders, pack, shards, the trainer). Change the format here and there only.

Layout of one scan (``renders/<scan_id>/``)::

    meta.json              cameras, normalization, rig, passes, provenance (see docs/format.md)
    body.npz               normalized body mesh + per-vertex part labels (when a body is used)
    <pass>/<view>.png      one image per pass and view, encodings below
    labels/<view>.png      annotated class ids (uint8, 255 = unlabelled), written by annotate

Every pass is stored as a PNG whose integer values decode losslessly to what readers get
(:func:`decode`): the shard packer stores the same integers, so renders -> shards is bit exact.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .png import encode_png

FORMAT_NAME = "humancrafter-renders"
FORMAT_VERSION = 1
META_FILE = "meta.json"
BODY_FILE = "body.npz"
LABELS_DIR = "labels"
FUSED_LABELS_DIR = "labels_fused"  # hcdata labels fuse: every view, from the labelled ones

# Depth is stored as uint16 in units of 1/DEPTH_SCALE normalized units (0 = background):
# 1e-4 resolution, 6.55 maximum, enough for any rig camera looking into [-1, 1]^3.
DEPTH_SCALE = 10000.0
NORMAL_SCALE = 65535.0


@dataclass(frozen=True)
class PassSpec:
    name: str
    channels: int
    dtype: str  # stored integer dtype
    decoded: str  # dtype readers receive
    doc: str


PASSES: dict[str, PassSpec] = {
    p.name: p
    for p in (
        PassSpec("rgb", 3, "uint8", "uint8", "unlit albedo (texture or vertex colour), sRGB, RGB order"),
        PassSpec("alpha", 1, "uint8", "uint8", "coverage mask, 0 or 255, exact (no MSAA)"),
        PassSpec("depth", 1, "uint16", "float32", "camera-space z in normalized units, 0 = background"),
        PassSpec("normal", 3, "uint16", "float32", "scan normal, world space, unit; 0 on background"),
        PassSpec("body_normal", 3, "uint16", "float32", "body normal, world space, unit; 0 off body"),
        PassSpec("body_depth", 1, "uint16", "float32", "body camera-space z, 0 off body"),
        PassSpec("parts", 1, "uint8", "uint8", "body part class ids (Sapiens 28), 255 off body"),
        PassSpec("rgb_lit", 3, "uint8", "uint8", "shaded colour for a quick look (optional)"),
        PassSpec("face_id", 3, "uint8", "int32", "scan triangle index + 1 (0 = background), 24-bit in RGB"),
        PassSpec("gt_labels", 1, "uint8", "uint8", "the scan's own class ids per triangle, 0 off the scan, "
                 "255 unknown (only when the scan brings labels)"),
        PassSpec("prior", 1, "uint8", "uint8", "garment-aware prior class ids per triangle, 0 off the "
                 "scan, 255 undecided (only with a body)"),
    )
}
BODY_PASSES = ("body_normal", "body_depth", "parts")
# Per-triangle class passes: a lookup of one id per scan triangle on the triangle-id draw.
# "prior" needs a body; "gt_labels" is added whenever the scan brings its own labels.
FACE_LABEL_PASSES = ("gt_labels", "prior")
# Every entry has these; the rest are optional (docs/format.md, "Which passes an entry has"):
# ingested captures have no scan, hence none of SCAN_PASSES (nor surface.npz).
CORE_PASSES = ("rgb", "alpha")
SCAN_PASSES = ("depth", "normal", "face_id", "prior", "gt_labels", "rgb_lit")
DEFAULT_PASSES = ("rgb", "alpha", "depth", "normal", "body_normal", "body_depth", "parts", "face_id", "prior")
SURFACE_FILE = "surface.npz"  # welded scan triangles, for label fusion (docs/format.md)
FACE_ID_MAX = (1 << 24) - 1  # face_id holds triangle index + 1 in 24 bits


class FormatError(ValueError):
    """A renders folder or file that does not follow the format."""


# Names read from data (scan ids, view names) become folder and file names and appear in the
# labeller's HTML: only these are accepted, everywhere (render refuses others, readers check).
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def folder_problem(d: Path) -> str | None:
    """Why a folder of a scan (``labels/``, ``labels_fused/``) that is there cannot be read: a
    symlink loop or dangling link, a file in its place, no permission; None when it is a
    readable folder or absent. (pathlib's is_file() inside it would just say False.)"""
    try:
        if os.path.islink(d) and not os.path.exists(d):
            return f"{d}: a symlink that leads nowhere (a loop, or its target is gone)"
        if not os.path.lexists(d):
            return None
        if not os.path.isdir(d):
            return f"{d}: not a folder"
        os.listdir(d)
    except OSError as e:
        return f"{d}: unreadable ({e.strerror or type(e).__name__})"
    return None


def check_name(kind: str, name: str, where) -> str:
    """``name`` if it matches SAFE_NAME, else FormatError naming ``where``, the kind and the name."""
    if not isinstance(name, str) or not SAFE_NAME.fullmatch(name):
        raise FormatError(f"{where}: {kind} {name!r} is not a safe name (letters, digits, '.', '_', '-'; "
                          f"starting with a letter or digit; at most 128 characters)")
    return name


# ---------------------------------------------------------------- encodings
def encode(pass_name: str, value: np.ndarray) -> np.ndarray:
    """Decoded array -> the stored integer array."""
    if pass_name in ("depth", "body_depth"):
        if value.max(initial=0) * DEPTH_SCALE > 65535:
            raise FormatError(f"{pass_name}: depth {value.max():.3f} beyond the uint16 range")
        return np.round(np.clip(value, 0, None) * DEPTH_SCALE).astype(np.uint16)
    if pass_name in ("normal", "body_normal"):
        return np.round((np.clip(value, -1, 1) + 1.0) * 0.5 * NORMAL_SCALE).astype(np.uint16)
    if pass_name == "face_id":
        ids = np.asarray(value)
        if ids.min(initial=0) < 0 or ids.max(initial=0) > FACE_ID_MAX:
            raise FormatError(f"face_id: ids outside 0..{FACE_ID_MAX}")
        # little-endian bytes of the id: R = bits 0-7, G = 8-15, B = 16-23
        return np.ascontiguousarray(ids.astype("<u4").view(np.uint8).reshape(ids.shape + (4,))[..., :3])
    spec = PASSES[pass_name]
    return np.ascontiguousarray(value.astype(spec.dtype))


def decode(pass_name: str, stored: np.ndarray) -> np.ndarray:
    """Stored integer array -> what readers get (float32 depth/normals, uint8 otherwise)."""
    if pass_name in ("depth", "body_depth"):
        return stored.astype(np.float32) / np.float32(DEPTH_SCALE)
    if pass_name in ("normal", "body_normal"):
        n = stored.astype(np.float32)
        n *= np.float32(2.0 / NORMAL_SCALE)
        n -= np.float32(1.0)
        # Unit normals come back within 3e-5 of unit length, so no renormalization; background
        # is stored as the zero vector (32768 each) and any short vector decodes to exactly 0.
        n[np.einsum("...c,...c->...", n, n) < 0.25] = 0.0
        return n
    if pass_name == "face_id":
        s = stored.astype(np.int32)
        return s[..., 0] | (s[..., 1] << 8) | (s[..., 2] << 16)
    return stored


def write_png(path: Path, stored: np.ndarray) -> None:
    """Write an encoded array as PNG atomically (RGB order in memory, as everywhere)."""
    # "up" filter, fast level-1 deflate (hcdata/png.py): the same pixels as any PNG encoder
    try:
        data = encode_png(stored)
    except ValueError as e:
        raise FormatError(f"{path}: PNG encoding failed: {e}") from None
    atomic_write_bytes(path, data)


def read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(f"{path}: missing or unreadable image")
    return img[..., ::-1].copy() if img.ndim == 3 else img


def pass_path(scan_dir: Path, pass_name: str, view: str) -> Path:
    return Path(scan_dir) / pass_name / f"{view}.png"


def label_path(scan_dir: Path, view: str) -> Path:
    return Path(scan_dir) / LABELS_DIR / f"{view}.png"


# ---------------------------------------------------------------- atomic files
def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK = _read_umask()  # read once: os.umask can only be read by setting it (not thread-safe)


def honour_umask(fd_or_path) -> None:
    """mkstemp creates 0600 files; outputs are shared datasets: give them 0666 & ~umask."""
    mode = 0o666 & ~UMASK
    if isinstance(fd_or_path, int):
        os.fchmod(fd_or_path, mode)
    else:
        os.chmod(fd_or_path, mode)


def with_path(e: OSError, path) -> OSError:
    """The same OSError naming ``path`` (ENOSPC from a write names no file)."""
    if e.filename:
        return e
    out = type(e)(e.errno, e.strerror or os.strerror(e.errno or 0), str(path))
    out.__cause__ = e
    return out


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as e:
        raise with_path(e, path) from None
    try:
        honour_umask(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise with_path(e, path) from None
        raise


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())


def utc_now() -> str:
    """Timestamp for records and manifests (UTC, seconds)."""
    from datetime import datetime, timezone

    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def sha256_file(path: Path, bufsize: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def read_checked_json(path: Path, name: str, version: int, error=None, missing: str = "missing") -> dict:
    """A JSON file whose "format" and "version" fields must be ``name`` and ``version``;
    every problem raises ``error`` (FormatError by default) naming the file."""
    error = error or FormatError
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise error(f"{path}: not valid JSON (nested too deeply)") from None
    except OSError as e:
        raise error(f"{path}: unreadable ({e.strerror})") from None
    if not isinstance(obj, dict):
        raise error(f"{path}: expected a JSON object, found {type(obj).__name__}")
    if obj.get("format") != name:
        raise error(f"{path}: format is {obj.get('format')!r}, expected {name!r}")
    if obj.get("version") != version:
        raise error(f"{path}: version {obj.get('version')} not supported (reader is v{version})")
    return obj


def read_meta(scan_dir: Path) -> dict:
    return read_checked_json(Path(scan_dir) / META_FILE, FORMAT_NAME, FORMAT_VERSION,
                             missing="missing (scan not rendered, or rendering did not finish)")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the
    system or file system cannot (the caller falls back to two renames)."""
    global _RENAMEAT2
    if _RENAMEAT2 is None:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            _RENAMEAT2 = libc.renameat2
            _RENAMEAT2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        except (OSError, AttributeError):
            _RENAMEAT2 = False
    if not _RENAMEAT2:
        return False
    import ctypes

    at_fdcwd, rename_exchange = -100, 2
    if _RENAMEAT2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


_RENAMEAT2 = None
# Test hook: called between the two renames of the fallback swap (a kill there is what
# hcdata.publish.sweep repairs).
SWAP_HOOK = None


def publish_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Move a finished temp folder into place; an existing folder is replaced whole, in one
    atomic exchange where the file system allows it (``final_dir`` is never missing), else by
    two renames through a unique ``.old-<name>-<pid>-<random>`` that hcdata.publish.sweep puts
    back if a kill falls between them."""
    tmp_dir, final_dir = Path(tmp_dir), Path(final_dir)
    if os.path.lexists(final_dir) and _exchange(tmp_dir, final_dir):
        shutil.rmtree(tmp_dir, ignore_errors=True)  # tmp_dir now holds the previous folder
        return
    if final_dir.exists():
        old = Path(tempfile.mkdtemp(prefix=f".old-{final_dir.name}-{os.getpid()}-", dir=final_dir.parent))
        os.replace(final_dir, old)  # onto the empty placeholder
        if SWAP_HOOK is not None:
            SWAP_HOOK(old)
        os.replace(tmp_dir, final_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp_dir, final_dir)
