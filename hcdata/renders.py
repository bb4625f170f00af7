"""Read a rendered scan: cameras, normalization and, lazily, each view's passes.

    scan = load_scan("renders/0001")
    cam = scan.camera("full_000")          # K, w2c (OpenCV), tier
    depth = scan.read("full_000", "depth")  # float32 H×W, normalized units
    scan.views["full_000"]["rgb"]          # same thing, mapping style
"""
from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from . import format as fmt


@dataclass(frozen=True)
class Camera:
    name: str
    tier: str
    K: np.ndarray  # 3×3 pixels
    w2c: np.ndarray  # 4×4 OpenCV world-to-camera
    width: int
    height: int
    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0

    def to_json(self) -> dict:
        return {
            "name": self.name, "tier": self.tier, "width": self.width, "height": self.height,
            "azimuth_deg": self.azimuth_deg, "elevation_deg": self.elevation_deg,
            "K": np.asarray(self.K).tolist(), "w2c": np.asarray(self.w2c).tolist(),
        }

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        return cls(
            name=d["name"], tier=d["tier"], K=np.array(d["K"], dtype=np.float64),
            w2c=np.array(d["w2c"], dtype=np.float64), width=int(d["width"]),
            height=int(d["height"]), azimuth_deg=float(d.get("azimuth_deg", 0.0)),
            elevation_deg=float(d.get("elevation_deg", 0.0)),
        )


@dataclass(frozen=True)
class Normalization:
    """x_normalized = (x_source - center) * scale."""

    center: np.ndarray
    scale: float

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4) * self.scale
        T[3, 3] = 1.0
        T[:3, 3] = -self.center * self.scale
        return T

    def to_source(self, pts: np.ndarray) -> np.ndarray:
        return pts / self.scale + self.center

    def to_json(self) -> dict:
        return {"center": np.asarray(self.center).tolist(), "scale": float(self.scale),
                "source_to_normalized": self.matrix.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Normalization":
        return cls(center=np.array(d["center"], dtype=np.float64), scale=float(d["scale"]))


class _View(Mapping):
    """Lazy mapping pass name -> decoded array for one view."""

    def __init__(self, scan: "RenderedScan", view: str):
        self._scan, self._view = scan, view

    def __getitem__(self, pass_name: str) -> np.ndarray:
        if pass_name not in self._scan.passes:
            raise KeyError(pass_name)
        return self._scan.read(self._view, pass_name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._scan.passes)

    def __len__(self) -> int:
        return len(self._scan.passes)


class RenderedScan:
    def __init__(self, path: Path, meta: dict):
        self.path = Path(path)
        self.meta = meta
        self.scan_id: str = meta["scan_id"]
        self.passes: tuple[str, ...] = tuple(meta["passes"])
        self.cameras: list[Camera] = [Camera.from_json(c) for c in meta["cameras"]]
        self.normalization = Normalization.from_json(meta["normalization"])
        self._by_name = {c.name: c for c in self.cameras}

    @property
    def view_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, view: str) -> Camera:
        try:
            return self._by_name[view]
        except KeyError:
            raise KeyError(f"{self.path}: no view named {view!r}") from None

    @cached_property
    def views(self) -> dict[str, _View]:
        return {name: _View(self, name) for name in self.view_names}

    def read_stored(self, view: str, pass_name: str) -> np.ndarray:
        """The pass exactly as stored (integers); what the shard packer copies."""
        self.camera(view)
        if pass_name not in self.passes:
            raise KeyError(f"{self.path}: pass {pass_name!r} was not rendered (have {self.passes})")
        cam = self.camera(view)
        path = fmt.pass_path(self.path, pass_name, view)
        return check_stored(path, fmt.read_png(path), pass_name, (cam.height, cam.width))

    def read(self, view: str, pass_name: str) -> np.ndarray:
        return fmt.decode(pass_name, self.read_stored(view, pass_name))

    # ---- the subject's surface: the scan's, or the body inside the mask for captures
    @property
    def has_scan_passes(self) -> bool:
        """False for ingested captures (docs/format.md: depth, normal, face_id are optional)."""
        return "depth" in self.passes

    def surface_depth(self, view: str) -> np.ndarray:
        """Camera z of the subject per pixel (0 = none): the scan's ``depth`` pass, or, for an
        entry without one (a capture), ``body_depth`` where the mask (alpha) covers it: 3D
        reasoning (propagation, consistency) then goes through the body inside the mask."""
        if "depth" in self.passes:
            return self.read(view, "depth")
        if "body_depth" not in self.passes:
            raise KeyError(f"{self.path}: neither a depth nor a body_depth pass (have {self.passes})")
        d = self.read(view, "body_depth")
        if "alpha" in self.passes:
            d[self.read(view, "alpha") == 0] = 0.0
        return d

    # ---- labels written by the annotator
    def labelled_views(self) -> list[str]:
        d = self.path / fmt.LABELS_DIR
        return [v for v in self.view_names if (d / f"{v}.png").is_file()]

    def labels(self, view: str) -> np.ndarray | None:
        p = fmt.label_path(self.path, view)
        return fmt.read_png(p) if p.is_file() else None

    # ---- the body used for the render
    @cached_property
    def body(self) -> dict | None:
        """Normalized body mesh: vertices (V×3), faces (F×3), parts (V,) class ids; None w/o body."""
        p = self.path / fmt.BODY_FILE
        if not p.is_file():
            return None
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # ---- the scan's triangles (for label fusion)
    @cached_property
    def surface_faces(self) -> np.ndarray | None:
        """F×3 int32 welded scan triangles (surface.npz), indexed like the face_id pass; None
        for renders made before the face_id pass existed."""
        p = self.path / fmt.SURFACE_FILE
        if not p.is_file():
            return None
        return read_surface(p)

    def __repr__(self) -> str:
        return f"RenderedScan({self.scan_id!r}, {len(self.cameras)} views, passes={self.passes})"


# Names read from meta.json become folder and file names (labels/<view>.png) and URL segments:
# the one pattern of hcdata.format (letters, digits, '.', '_', '-', no leading dot); '..' is
# refused on top, so no name can be a path.
SAFE_NAME = fmt.SAFE_NAME


def check_names(meta: dict, where: Path) -> None:
    """Refuse a scan whose id or camera names are not plain safe names (one line, naming the file)."""
    cams = meta.get("cameras") if isinstance(meta.get("cameras"), list) else []
    names = [("scan_id", meta.get("scan_id"))] + [("camera name", c.get("name") if isinstance(c, dict)
                                                    else c) for c in cams]
    for what, name in names:
        if not isinstance(name, str) or not SAFE_NAME.fullmatch(name) or ".." in name:
            raise fmt.FormatError(f"{where}: unsafe {what} {str(name)[:80]!r} (only letters, digits, "
                                  "'.', '_', '-'; no leading dot, no '..')")
    seen = [n for _w, n in names[1:]]
    if len(set(seen)) != len(seen):
        raise fmt.FormatError(f"{where}: camera names repeat ({sorted({n for n in seen if seen.count(n) > 1})})")


def load_scan(path: str | Path) -> RenderedScan:
    path = Path(path)
    meta = fmt.read_meta(path)
    check_names(meta, path / fmt.META_FILE)
    check_meta(meta, path / fmt.META_FILE)
    return RenderedScan(path, meta)


# ---------------------------------------------------------------- validators every reader uses
def _finite_array(x, shape: tuple, what: str, where) -> None:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise fmt.FormatError(f"{where}: {what} is not an array of numbers") from None
    if a.shape != shape or not np.isfinite(a).all():
        raise fmt.FormatError(f"{where}: {what} must be {'×'.join(map(str, shape))} finite numbers, "
                              f"is shape {list(a.shape)}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_meta(meta: dict, where) -> None:
    """The meta.json fields readers use have their documented types and shapes (docs/format.md):
    passes (known names), cameras (name, tier, width, height, K 3×3, w2c 4×4), normalization;
    FormatError naming the file and the first field that does not."""
    passes = meta.get("passes")
    if not isinstance(passes, list) or not all(isinstance(p, str) and p in fmt.PASSES for p in passes):
        raise fmt.FormatError(f"{where}: passes must be a list of known pass names "
                              f"({', '.join(fmt.PASSES)}), is {str(passes)[:80]}")
    cams = meta.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise fmt.FormatError(f"{where}: cameras must be a non-empty list")
    for i, c in enumerate(cams):
        if not isinstance(c, dict):
            raise fmt.FormatError(f"{where}: cameras[{i}] is not an object")
        if not isinstance(c.get("tier"), str):
            raise fmt.FormatError(f"{where}: cameras[{i}].tier must be a string")
        for k in ("width", "height"):
            if not _is_int(c.get(k)) or not 0 < c[k] <= 16384:
                raise fmt.FormatError(f"{where}: cameras[{i}].{k} must be an integer in 1..16384, "
                                      f"is {str(c.get(k))[:40]}")
        for k in ("azimuth_deg", "elevation_deg"):
            if k in c and (not isinstance(c[k], (int, float)) or isinstance(c[k], bool) or not np.isfinite(c[k])):
                raise fmt.FormatError(f"{where}: cameras[{i}].{k} must be a finite number")
        _finite_array(c.get("K"), (3, 3), f"cameras[{i}].K", where)
        _finite_array(c.get("w2c"), (4, 4), f"cameras[{i}].w2c", where)
    norm = meta.get("normalization")
    if not isinstance(norm, dict):
        raise fmt.FormatError(f"{where}: normalization must be an object")
    _finite_array(norm.get("center"), (3,), "normalization.center", where)
    sc = norm.get("scale")
    if not isinstance(sc, (int, float)) or isinstance(sc, bool) or not (np.isfinite(sc) and sc > 0):
        raise fmt.FormatError(f"{where}: normalization.scale must be a positive number")


def check_stored(path, img: np.ndarray, pass_name: str, size: tuple[int, int]) -> np.ndarray:
    """A pass PNG as read has the pass's dtype, channel count and the view's H×W."""
    spec = fmt.PASSES[pass_name]
    shape = size if spec.channels == 1 else size + (spec.channels,)
    if img.shape != shape or img.dtype != np.dtype(spec.dtype):
        raise fmt.FormatError(f"{path}: {img.dtype}{list(img.shape)}, expected {spec.dtype}{list(shape)} "
                              f"for the {pass_name} pass")
    return img


def read_surface(path: Path) -> np.ndarray:
    """surface.npz's ``faces``: F×3 non-negative integer triangle corners; FormatError naming the
    file otherwise (empty, truncated, not a zip, no ``faces``, object or float arrays)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise fmt.FormatError(f"{path}: not an .npz archive")
            if "faces" not in z.files:
                raise fmt.FormatError(f"{path}: no 'faces' array (has {z.files[:5]})")
            faces = z["faces"]
    except fmt.FormatError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, KeyError) as e:
        why = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        raise fmt.FormatError(f"{path}: unreadable ({type(e).__name__}: {why})") from None
    if faces.dtype.kind not in "iu" or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise fmt.FormatError(f"{path}: faces must be a non-empty F×3 integer array, is "
                              f"{faces.dtype}{list(faces.shape)}")
    if faces.min() < 0:
        raise fmt.FormatError(f"{path}: faces hold negative vertex ids")
    return faces


def scan_entry_problem(p: Path) -> tuple[bool, str | None]:
    """(is a finished scan folder, why it cannot be read) for one entry of a renders folder: an
    unreadable folder, a symlink loop or a dangling link is a problem, never an exception; a
    plain file or a folder without meta.json (an unfinished render) is neither."""
    try:
        if p.is_symlink() and not os.path.exists(p):
            return False, "a symlink that leads nowhere (a loop, or its target is gone)"
        if not p.is_dir():
            return False, None
        return (p / fmt.META_FILE).is_file(), None
    except OSError as e:
        return False, f"unreadable ({e.strerror or type(e).__name__})"


def scan_entries(renders_dir: str | Path) -> tuple[list[Path], list[tuple[str, str]]]:
    """Finished scan folders under a renders folder (those with meta.json), sorted by id, and
    (name, problem) for the entries that could not be read (:func:`scan_entry_problem`): one bad
    scan folder is named, never the end of a run. An unreadable renders folder is a FormatError."""
    root = Path(renders_dir)
    try:
        names = sorted(os.listdir(root))
    except OSError as e:
        raise fmt.FormatError(f"{root}: cannot list the renders folder ({e.strerror or e})") from None
    good, bad = [], []
    for name in names:
        if name.startswith("."):
            continue
        ok, why = scan_entry_problem(root / name)
        if ok:
            good.append(root / name)
        elif why:
            bad.append((name, why))
    return good, bad


def list_scans(renders_dir: str | Path) -> list[Path]:
    """Finished scan folders under a renders folder (those with meta.json), sorted by id;
    unreadable entries are left out (:func:`scan_entries` names them)."""
    return scan_entries(renders_dir)[0]
