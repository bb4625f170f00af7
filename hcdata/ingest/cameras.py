"""Camera readers for real captures, converted exactly to the project's convention.

Both sources state pixel centres at integer coordinates (OpenCV's own convention); ours puts
them at +0.5 (hcdata/geometry.py), so the principal point moves by +0.5 and nothing else does.
World units stay the source's here; :func:`normalized_w2c` applies the entry's normalization.

- MVHumanNet (per outfit): ``camera_intrinsics.json`` (``intrinsics`` 3×3, one K for all
  cameras, at the full sensor size: 4096×3000 when ``camera_scale.pkl`` holds 120/65, else
  2448×2048), ``camera_extrinsics.json`` (``{"1_<camera>.png": {"rotation": 3×3,
  "translation": [mm]}}``), ``camera_scale.pkl`` (one float): x_cam = R·x + t with
  t = translation / 1000 · camera_scale.
- EasyMocap (ZJU-MoCap, DNA-Rendering, HuMMan, studio captures): OpenCV FileStorage YAML
  ``intri.yml`` (``names``, ``K_<cam>``, ``dist_<cam>`` or ``D_<cam>``, optional ``H_``/``W_``)
  and ``extri.yml`` (``Rot_<cam>`` 3×3 or ``R_<cam>`` Rodrigues, ``T_<cam>``): x_cam = R·x + T.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hcdata import geometry
from hcdata.scans import ScanError

MVH_FULL_SIZE = {"4096x3000": (4096, 3000), "2448x2048": (2448, 2048)}
MVH_SCALE_4096 = 120.0 / 65.0


class CameraError(ScanError):
    """A camera file that cannot be read or does not hold a valid camera."""


@dataclass(frozen=True)
class SourceCamera:
    """One calibrated camera in the project's convention, source world units.

    ``K`` is for an image of ``width``×``height`` pixels (pixel centres at +0.5); ``dist`` the
    source's distortion coefficients (empty or zeros: none)."""

    name: str
    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int
    dist: np.ndarray

    def resized(self, width: int, height: int) -> "SourceCamera":
        """The same camera for the image scaled to ``width``×``height`` (pixel edges map linearly)."""
        S = np.diag([width / self.width, height / self.height, 1.0])
        return SourceCamera(self.name, S @ self.K, self.w2c, int(width), int(height), self.dist)

    @property
    def distorted(self) -> bool:
        return bool(self.dist.size and np.abs(self.dist).max() > 0)


def _centre_shift(K_src: np.ndarray) -> np.ndarray:
    """Integer pixel centres (OpenCV, both sources) -> ours (+0.5)."""
    K = np.array(K_src, dtype=np.float64).reshape(3, 3)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def _w2c(R, t, where, name) -> np.ndarray:
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise CameraError(where, f"camera {name}: non-finite rotation or translation")
    if not geometry.is_rotation(R, tol=1e-4):
        raise CameraError(where, f"camera {name}: rotation is not orthonormal with det +1")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _check_K(K: np.ndarray, where, name) -> None:
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise CameraError(where, f"camera {name}: K is not a pinhole matrix ({K.tolist()})")


# ----------------------------------------------------------------------------- MVHumanNet
def read_camera_scale(path: Path) -> float:
    from hcdata.body import safe_pickle

    try:
        v = safe_pickle.load(path)
        s = float(np.asarray(v, dtype=np.float64).reshape(-1)[0])
    except (OSError, ValueError, TypeError, IndexError, EOFError, safe_pickle.UnsafePickleError) as e:
        raise CameraError(path, f"unreadable camera scale ({type(e).__name__}: {e})") from None
    if not np.isfinite(s) or s <= 0:
        raise CameraError(path, f"camera scale {s} is not a positive number")
    return s


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CameraError(path, "missing") from None
    except (OSError, ValueError) as e:
        raise CameraError(path, f"unreadable JSON ({e})") from None


def mvhumannet_full_size(camera_scale: float) -> tuple[int, int]:
    return (4096, 3000) if abs(camera_scale - MVH_SCALE_4096) < 1e-9 else (2448, 2048)


def mvh_camera_name(key: str) -> str:
    """``1_CC32871A059.png`` -> ``CC32871A059`` (the name after the last ``_``, no extension)."""
    return key.rsplit(".", 1)[0].rsplit("_", 1)[-1]


def read_mvhumannet(folder: Path) -> dict[str, SourceCamera]:
    """Cameras of one MVHumanNet outfit folder, K at the full sensor size."""
    folder = Path(folder)
    ipath, epath = folder / "camera_intrinsics.json", folder / "camera_extrinsics.json"
    scale = read_camera_scale(folder / "camera_scale.pkl")
    intr, extr = _read_json(ipath), _read_json(epath)
    try:
        K = _centre_shift(intr["intrinsics"])
    except (KeyError, TypeError, ValueError) as e:
        raise CameraError(ipath, f"no 3×3 'intrinsics' ({type(e).__name__}: {e})") from None
    dist = np.asarray(intr.get("dist") or [], np.float64).reshape(-1)
    if not isinstance(extr, dict) or not extr:
        raise CameraError(epath, "no cameras")
    W, H = mvhumannet_full_size(scale)
    cams = {}
    for key, c in extr.items():
        name = mvh_camera_name(str(key))
        _check_K(K, ipath, name)
        try:
            R, t = c["rotation"], np.asarray(c["translation"], np.float64) / 1000.0 * scale
        except (KeyError, TypeError, ValueError) as e:
            raise CameraError(epath, f"camera {key}: no rotation/translation ({e})") from None
        if name in cams:
            raise CameraError(epath, f"camera name {name} appears twice")
        cams[name] = SourceCamera(name, K.copy(), _w2c(R, t, epath, name), W, H, dist)
    return cams


# ----------------------------------------------------------------------------- EasyMocap
def _fs_open(path: Path):
    if not Path(path).is_file():
        raise CameraError(path, "missing")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # cv2 raises SystemError on some parse errors
        raise CameraError(path, f"not an OpenCV FileStorage YAML ({_cv_reason(e)})") from None
    if not fs.isOpened():
        raise CameraError(path, "not an OpenCV FileStorage YAML")
    return fs


def _cv_reason(e: BaseException) -> str:
    """OpenCV's own words without its source location: the last line, after "error: (...)"."""
    lines = str(e.__cause__ or e).strip().splitlines() or [type(e).__name__]
    last = lines[-1]
    if "error: (" in last:
        last = last.split("error: (", 1)[1].split(") ", 1)[-1]
    return last[:160]


def _fs_mat(fs, key, path):
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    try:
        m = node.mat()
    except (cv2.error, SystemError) as e:  # e.g. `nan` (OpenCV's YAML spells it .nan) or text in data
        raise CameraError(path, f"{key}: not a matrix of numbers (OpenCV: {_cv_reason(e)}; "
                                f"NaN is written .nan and is refused anyway)") from None
    return None if m is None else np.asarray(m, np.float64)


def _fs_int(fs, key) -> int:
    n = fs.getNode(key)
    return int(n.real()) if not n.empty() and (n.isReal() or n.isInt()) else 0


def _fs_names(fs, path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise CameraError(path, "no 'names' list")
    out = []
    for i in range(node.size()):
        n = node.at(i)
        if n.isString():
            s = n.string()
        elif n.isInt() or (n.isReal() and float(n.real()).is_integer()):
            s = str(int(n.real()))
        else:  # a list, a map or a fraction where a camera name belongs ([/red] unquoted is a list)
            raise CameraError(path, f"names[{i}]: not a camera name (quote names that hold brackets)")
        if s and s != "none":
            out.append(s)
    return out


def read_easymocap(intri: Path, extri: Path) -> dict[str, SourceCamera]:
    """Cameras from EasyMocap's intri.yml / extri.yml (sizes from H_/W_ when present, else 0:
    the caller sets them from the photos)."""
    fi, fe = _fs_open(intri), _fs_open(extri)
    try:
        cams = {}
        for name in _fs_names(fi, intri):
            Kraw = _fs_mat(fi, f"K_{name}", intri)
            if Kraw is None or Kraw.size != 9:
                raise CameraError(intri, f"camera {name}: no 3×3 K_{name}")
            K = _centre_shift(Kraw)
            _check_K(K, intri, name)
            dist = _fs_mat(fi, f"dist_{name}", intri)
            dist = _fs_mat(fi, f"D_{name}", intri) if dist is None else dist
            dist = np.zeros(0) if dist is None else dist.reshape(-1)
            if not np.isfinite(dist).all():
                raise CameraError(intri, f"camera {name}: non-finite distortion coefficients")
            R = _fs_mat(fe, f"Rot_{name}", extri)
            if R is None:
                rvec = _fs_mat(fe, f"R_{name}", extri)
                if rvec is None or rvec.size not in (3, 9):
                    raise CameraError(extri, f"camera {name}: no Rot_{name} or R_{name}")
                R = rvec.reshape(3, 3) if rvec.size == 9 else cv2.Rodrigues(rvec.reshape(3, 1))[0]
            T = _fs_mat(fe, f"T_{name}", extri)
            if T is None or T.size != 3:
                raise CameraError(extri, f"camera {name}: no T_{name}")
            W, H = _fs_int(fi, f"W_{name}"), _fs_int(fi, f"H_{name}")
            cams[name] = SourceCamera(name, K, _w2c(R, T, extri, name), max(W, 0), max(H, 0), dist)
    finally:
        fi.release()
        fe.release()
    if not cams:
        raise CameraError(intri, "no cameras listed under 'names'")
    return cams


# ----------------------------------------------------------------------------- normalization
def normalized_w2c(w2c: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    """World-to-camera for normalized points x_n = (x − center)·scale, with the camera frame
    scaled by the same factor (depth in normalized units, projection unchanged):
    x_cam_n = R·x_n + scale·(R·center + t)."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = scale * (R @ np.asarray(center, np.float64) + t)
    return out
