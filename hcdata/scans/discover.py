"""Find human scans on disk: one ``ScanSource`` per scan folder, broken folders included.

    for src in discover_scans(Path("THuman2.1")):
        if src.error:                       # a broken scan folder; the others still render
            print(src.error); continue
        scan = load_scan_mesh(src.mesh_path)   # hcdata.scans.mesh

Layouts (docs/body.md has the details):
  thuman   ``model/<id>/<id>.obj`` + ``smplx/<id>/smplx_param.pkl`` (root = the dataset or its
           ``model`` folder)
  2k2k     ``<id>/<id>.ply`` + an SMPL-X ``.json`` in the same folder or a parallel folder
  generic  ``<id>/`` holding exactly one mesh (obj/ply/glb/gltf/off/stl) and optionally a body
           file (params .pkl/.json/.npz named like a fit — smpl*, body*, *param*, *fit*, or the
           scan's id or mesh stem —, or a body mesh named body.*, smpl*.*, smplx*.*)

In every layout a scan folder may also hold ``body_fit.obj`` + ``body_fit.json``, written by
`hcdata fit`: the fitted body is used when the scan has no other body (a supplied fit wins), and
``body_fit.json`` (the fit report) is never taken for body params.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from .errors import ScanError

MESH_EXTS = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")
PARAM_EXTS = (".pkl", ".json", ".npz")
# Names that mark a mesh in a scan folder as the body fit, not the scan.
_BODY_MESH_RE = re.compile(r"^(body([_\-.].*)?|smpl.*)$", re.IGNORECASE)
_PARAMS_HINT_RE = re.compile(r"smplx?|body|param|fit", re.IGNORECASE)
# What `hcdata fit` writes into a scan folder (docs/body.md, docs/format.md).
FIT_BODY_FILE = "body_fit.obj"
FIT_REPORT_FILE = "body_fit.json"



@dataclass(frozen=True)
class ScanSource:
    """One scan found on disk. ``error`` is set (and the paths may be None) for a broken folder."""

    scan_id: str
    layout: str  # 'thuman' | '2k2k' | 'generic'
    mesh_path: Path | None
    body_path: Path | None = None
    body_kind_hint: str | None = None  # 'smplx' | 'smpl' | 'mesh' | None (decide from the file)
    error: str | None = None

    def check(self) -> "ScanSource":
        if self.error:
            raise ScanError(self.mesh_path or self.scan_id, self.error)
        return self


def _mesh_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTS)


def _param_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in PARAM_EXTS
                  and p.name != FIT_REPORT_FILE)


def _fitted(d: Path) -> Path | None:
    """The body `hcdata fit` stored in scan folder ``d``, if any."""
    p = d / FIT_BODY_FILE
    return p if p.is_file() else None


def _kind_from_name(p: Path) -> str | None:
    n = p.name.lower()
    return "smplx" if "smplx" in n else "smpl" if "smpl" in n else None


def _subdirs(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))


def _find_in(dirs: list[Path], scan_id: str, names: tuple[str, ...], exts: tuple[str, ...]) -> Path | None:
    """First existing body file for ``scan_id`` in ``dirs``: <dir>/<id>/<name> or <dir>/<id>.<ext>."""
    for d in dirs:
        if d is None or not d.is_dir():
            continue
        sub = d / scan_id
        for n in names:
            if (sub / n).is_file():
                return sub / n
        if sub.is_dir():
            cands = [p for p in _param_files(sub) if p.suffix.lower() in exts]
            if len(cands) == 1:
                return cands[0]
        for e in exts:
            if (d / f"{scan_id}{e}").is_file():
                return d / f"{scan_id}{e}"
    return None


def _thuman_model_dir(root: Path) -> Path | None:
    if (root / "model").is_dir():
        return root / "model"
    if root.name.lower() == "model" or (root.parent / "smplx").is_dir():
        # The scans folder itself is THuman's `model` folder (smplx/ sits beside it).
        if any((d / f"{d.name}.obj").is_file() for d in _subdirs(root)):
            return root
    return None


def _generic(scan_dir: Path, body_dirs: list[Path]) -> ScanSource:
    sid = scan_dir.name
    meshes = _mesh_files(scan_dir)
    body_meshes = [p for p in meshes if _BODY_MESH_RE.match(p.stem)]
    scan_meshes = [p for p in meshes if p not in body_meshes]
    if not scan_meshes:
        return ScanSource(sid, "generic", None, error=f"{scan_dir}: no scan mesh ({', '.join(MESH_EXTS)})")
    if len(scan_meshes) > 1:
        names = ", ".join(p.name for p in scan_meshes)
        return ScanSource(sid, "generic", None,
                          error=f"{scan_dir}: ambiguous, {len(scan_meshes)} meshes ({names}); keep one")
    mesh = scan_meshes[0]
    # Side files count as body params only when named like a fit (smplx_param.pkl, body.json,
    # <id>.npz): a scan folder also holds labels.json, metadata.json, ... that are not bodies.
    params = [p for p in _param_files(scan_dir) if _PARAMS_HINT_RE.search(p.stem) or p.stem in (sid, mesh.stem)]
    cands = [(p, _kind_from_name(p)) for p in params] + [(p, "mesh") for p in body_meshes
                                                         if p.name != FIT_BODY_FILE]
    if len(cands) > 1:
        names = ", ".join(p.name for p, _ in cands)
        return ScanSource(sid, "generic", mesh, error=f"{scan_dir}: ambiguous body files ({names}); keep one")
    if cands:
        return ScanSource(sid, "generic", mesh, cands[0][0], cands[0][1])
    bp = _find_in(body_dirs, sid, ("smplx_param.pkl",), PARAM_EXTS + MESH_EXTS)
    hint = None if bp is None else ("mesh" if bp.suffix.lower() in MESH_EXTS else _kind_from_name(bp))
    if bp is None and _fitted(scan_dir):
        bp, hint = _fitted(scan_dir), "mesh"
    return ScanSource(sid, "generic", mesh, bp, hint)


def discover_scans(root: Path, body_dir: Path | None = None) -> list[ScanSource]:
    """All scans under ``root`` sorted by id; broken folders come back with ``error`` set.

    ``body_dir`` overrides where body fits are looked up (``<body_dir>/<id>/<file>`` or
    ``<body_dir>/<id>.<ext>``); without it each layout's usual place is used.
    """
    root = Path(root)
    if not root.is_dir():
        raise ScanError(root, "scans folder not found")
    body_dirs = [Path(body_dir)] if body_dir is not None else []
    out: list[ScanSource] = []
    model_dir = _thuman_model_dir(root)
    if model_dir is not None:
        smplx_dirs = body_dirs or [model_dir.parent / "smplx", model_dir.parent / "smplx_param"]
        for d in _subdirs(model_dir):
            obj = d / f"{d.name}.obj"
            if not obj.is_file():
                out.append(_generic(d, body_dirs))
                continue
            bp = _find_in(smplx_dirs, d.name, ("smplx_param.pkl",), (".pkl",))
            if bp is None and _fitted(d):
                out.append(ScanSource(d.name, "thuman", obj, _fitted(d), "mesh"))
                continue
            out.append(ScanSource(d.name, "thuman", obj, bp, "smplx" if bp else None))
        return sorted(out, key=lambda s: s.scan_id)

    # 2K2K keeps fits beside the scans or in a parallel folder next to the scans folder.
    parallel = [root.parent / n for n in ("smplx", "smplx_param", "smplx_params", "smpl_params")]
    for d in _subdirs(root):
        ply = d / f"{d.name}.ply"
        others = [p for p in _mesh_files(d) if p != ply and not _BODY_MESH_RE.match(p.stem)]
        if ply.is_file() and not others:
            jsons = [p for p in d.iterdir() if p.suffix.lower() == ".json" and p.name != FIT_REPORT_FILE]
            bp = jsons[0] if len(jsons) == 1 else None
            if len(jsons) > 1:
                out.append(ScanSource(d.name, "2k2k", ply, error=(
                    f"{d}: ambiguous body files ({', '.join(sorted(p.name for p in jsons))}); keep one")))
                continue
            if bp is None:
                bp = _find_in(body_dirs or parallel, d.name, (), (".json",))
            if bp is not None:
                out.append(ScanSource(d.name, "2k2k", ply, bp, _kind_from_name(bp) or "smplx"))
                continue
        out.append(_generic(d, body_dirs))
    return sorted(out, key=lambda s: s.scan_id)
