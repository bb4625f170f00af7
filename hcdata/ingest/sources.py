"""Find the frames of real captures: one :class:`CaptureFrame` (= one renders entry) per
(capture, frame), with its cameras, photos, masks and body.

MVHumanNet outfit folder (``camera_extrinsics.json`` inside)::

    <outfit>/camera_intrinsics.json camera_extrinsics.json camera_scale.pkl
    <outfit>/images_lr/<camera>/0005_img.jpg      (or images/)
    <outfit>/fmask_lr/<camera>/0005_img_fmask.png (or fmask/; the file whose name starts with 0005)
    <outfit>/smplx/smplx_mesh/000000.obj          (image index 5·(k + 1) <-> body k)

Calibrated multi-view folder (EasyMocap convention: ``intri.yml`` inside)::

    <capture>/intri.yml extri.yml
    <capture>/images/<camera>/<frame>.<jpg|png>   <capture>/masks/<camera>/<frame>*.<png|jpg>
    <capture>/<smplx|smpl|bodies>/<frame>.<obj|ply> (a body mesh) or .<json|npz|pkl> (params)

ROOT may be one such folder or a folder of them. Entry ids: ``<folder>_<frame>``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from hcdata.scans import ScanError

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
MESH_EXTS = (".obj", ".ply")
PARAM_EXTS = (".json", ".npz", ".pkl")
BODY_DIRS = ("smplx", "smpl", "bodies", "body")


@dataclass
class CaptureFrame:
    scan_id: str  # the entry id (named like a scan: the run and its helpers are shared)
    layout: str  # mvhumannet | multiview
    root: Path  # the capture folder
    frame: str
    photos: dict[str, Path]  # camera -> photo
    masks: dict[str, Path | None]  # camera -> mask (None: no mask found)
    body_path: Path | None
    body_kind: str | None  # "mesh" | None (params)
    mesh_path: None = None  # no scan mesh (failures.json names the entry instead)
    problems: list[str] = field(default_factory=list)
    error: tuple[str, str] | None = None  # (path, reason): the capture folder could not be read

    @property
    def error_line(self) -> str | None:
        return None if self.error is None else str(ScanError(*self.error))

    def check(self) -> None:
        if self.error is not None:
            raise ScanError(*self.error)
        if self.body_path is None:
            raise ScanError(self.root, f"frame {self.frame}: no body mesh or params "
                                       f"({'; '.join(self.problems) or 'none found'})")
        if not self.photos:
            raise ScanError(self.root, f"frame {self.frame}: no photo from any camera")


def parse_frames(spec: str | None):
    """``None``/``all`` -> everything; ``a:b[:step]`` (b exclusive, either end open); ``3,7,75``."""
    if spec is None or spec.strip() in ("", "all"):
        return lambda k: True
    spec = spec.strip()
    try:
        if ":" in spec:
            parts = [p.strip() for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError
            a = int(parts[0]) if parts[0] else 0
            b = int(parts[1]) if len(parts) > 1 and parts[1] else None
            step = int(parts[2]) if len(parts) > 2 and parts[2] else 1
            if step < 1:
                raise ValueError
            return lambda k: k >= a and (b is None or k < b) and (k - a) % step == 0
        wanted = {int(x) for x in spec.split(",") if x.strip()}
        return lambda k: k in wanted
    except ValueError:
        raise ValueError(f"--frames {spec!r}: expected all, a:b[:step] or a list like 0,5,75") from None


def _images(d: Path) -> list[Path]:
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS
                  and not p.name.startswith("."))


def _first_dir(root: Path, names) -> Path | None:
    return next((root / n for n in names if (root / n).is_dir()), None)


def _mask_for(mask_dir: Path | None, camera: str, prefix: str, exact_stem: bool = False) -> Path | None:
    if mask_dir is None:
        return None
    cands = [p for p in _images(mask_dir / camera) if p.name.startswith(prefix)]
    if exact_stem:
        exact = [p for p in cands if p.stem == prefix]
        cands = exact or cands
    return cands[0] if cands else None


# ----------------------------------------------------------------------------- MVHumanNet
_MVH_IMG = re.compile(r"([0-9]+)_img\b", re.ASCII)


def frame_number(stem: str) -> int | None:
    """The frame number a file stem names (ASCII digits only: ``str.isdigit`` also takes ``²``,
    which ``int`` refuses), else None."""
    return int(stem) if stem.isascii() and stem.isdigit() else None


def mvhumannet_frames(outfit: Path, frames=None, body_models: Path | None = None) -> list[CaptureFrame]:
    outfit = Path(outfit)
    img_dir = _first_dir(outfit, ("images_lr", "images"))
    mask_dir = _first_dir(outfit, ("fmask_lr", "fmask"))
    if img_dir is None:
        raise ScanError(outfit, "no images_lr/ or images/ folder")
    select = frames or (lambda k: True)
    by_k: dict[int, dict[str, Path]] = {}
    prefix: dict[int, str] = {}
    for cam_dir in sorted(p for p in img_dir.iterdir() if p.is_dir()):
        for photo in _images(cam_dir):
            m = _MVH_IMG.match(photo.name)
            if not m or int(m.group(1)) % 5 or int(m.group(1)) < 5:
                continue
            k = int(m.group(1)) // 5 - 1
            if select(k):
                by_k.setdefault(k, {})[cam_dir.name] = photo
                prefix[k] = m.group(1)
    out = []
    for k in sorted(by_k):
        photos = by_k[k]
        masks = {c: _mask_for(mask_dir, c, prefix[k]) for c in photos}
        mesh = outfit / "smplx" / "smplx_mesh" / f"{k:06d}.obj"
        body, kind, problems = None, None, []
        if mesh.is_file():
            body, kind = mesh, "mesh"
        elif body_models is not None:
            params = [p for ext in PARAM_EXTS for p in (outfit / "smplx").glob(f"*/{k:06d}{ext}")
                      if p.parent.name != "smplx_mesh"]
            body = params[0] if params else None
        if body is None:
            problems.append(f"no {mesh.relative_to(outfit)}" + ("" if body_models else
                                                                 " (params need --body-models)"))
        out.append(CaptureFrame(f"{outfit.name}_{k:06d}", "mvhumannet", outfit, f"{k:06d}", photos, masks,
                                body, kind, problems=problems))
    return out


# ----------------------------------------------------------------------------- multi-view
def _body_for(root: Path, stem: str, body_models: Path | None) -> tuple[Path | None, str | None]:
    for d in BODY_DIRS:
        for ext in MESH_EXTS:
            if (root / d / f"{stem}{ext}").is_file():
                return root / d / f"{stem}{ext}", "mesh"
    if body_models is not None:
        for d in BODY_DIRS:
            for ext in PARAM_EXTS:
                if (root / d / f"{stem}{ext}").is_file():
                    return root / d / f"{stem}{ext}", None
    return None, None


def multiview_frames(root: Path, frames=None, body_models: Path | None = None) -> list[CaptureFrame]:
    root = Path(root)
    img_dir = root / "images"
    if not img_dir.is_dir():
        raise ScanError(root, "no images/ folder")
    mask_dir = _first_dir(root, ("masks", "mask"))
    select = frames or (lambda k: True)
    by_stem: dict[str, dict[str, Path]] = {}
    for cam_dir in sorted(p for p in img_dir.iterdir() if p.is_dir()):
        for photo in _images(cam_dir):
            by_stem.setdefault(photo.stem, {})[cam_dir.name] = photo
    stems = sorted(by_stem)
    out = []
    for pos, stem in enumerate(stems):
        number = frame_number(stem)
        if not select(pos if number is None else number):
            continue
        photos = by_stem[stem]
        body, kind = _body_for(root, stem, body_models)
        problems = [] if body else [f"no {'|'.join(BODY_DIRS)}/{stem}.<obj|ply>"
                                    + (" or params" if body_models else " (params need --body-models)")]
        out.append(CaptureFrame(f"{root.name}_{stem}", "multiview", root, stem, photos,
                                {c: _mask_for(mask_dir, c, stem, exact_stem=True) for c in photos},
                                body, kind, problems=problems))
    return out


def discover(root: Path, layout: str, frames=None, body_models: Path | None = None) -> list[CaptureFrame]:
    """Every frame under ROOT (one capture folder or a folder of them), sorted by entry id."""
    root = Path(root)
    marker, finder = {"mvhumannet": ("camera_extrinsics.json", mvhumannet_frames),
                      "multiview": ("intri.yml", multiview_frames)}[layout]
    folders = [root] if (root / marker).is_file() else sorted(
        p for p in root.iterdir() if p.is_dir() and (p / marker).is_file())
    if not folders:
        raise ScanError(root, f"no {layout} capture here (no {marker} in it or its sub-folders)")
    out = []
    for f in folders:
        try:
            out += finder(f, frames, body_models)
        except (ScanError, OSError, ValueError) as e:
            err = ((str(e.path), e.reason) if isinstance(e, ScanError)
                   else (str(f), f"cannot list its frames ({type(e).__name__}: {e})"))
            if folders == [root]:
                raise ScanError(*err) from None
            # one unreadable capture fails alone (its folder name as the entry id); the rest go on
            out.append(CaptureFrame(f.name, layout, f, "*", {}, {}, None, None, error=err))
    return sorted(out, key=lambda e: e.scan_id)
