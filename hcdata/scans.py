"""Find human scans on disk and load them into one plain, validated representation.

    for src in discover_scans(Path("THuman2.1")):
        if src.error:                       # a broken scan folder; the others still render
            print(src.error); continue
        scan = load_scan_mesh(src.mesh_path)   # ScanMesh: trimesh + plain albedo (uv+texture | colours)

Layouts (docs/body.md has the details):
  thuman   ``model/<id>/<id>.obj`` + ``smplx/<id>/smplx_param.pkl`` (root = the dataset or its
           ``model`` folder)
  2k2k     ``<id>/<id>.ply`` + an SMPL-X ``.json`` in the same folder or a parallel folder
  generic  ``<id>/`` holding exactly one mesh (obj/ply/glb/gltf/off/stl) and optionally a body
           file (params .pkl/.json/.npz, or a body mesh named body.*, smpl*.*, smplx*.*)
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

log = logging.getLogger(__name__)

MESH_EXTS = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")
PARAM_EXTS = (".pkl", ".json", ".npz")
NEUTRAL_GREY = (180, 180, 180)
# Names that mark a mesh in a scan folder as the body fit, not the scan.
_BODY_MESH_RE = re.compile(r"^(body([_\-.].*)?|smpl.*)$", re.IGNORECASE)
_PARAMS_HINT_RE = re.compile(r"smplx?|body|param|fit", re.IGNORECASE)


class ScanError(ValueError):
    """A problem with one input file; ``str()`` is one line naming the file and the problem."""

    def __init__(self, path, reason: str):
        self.path = Path(path)
        self.reason = " ".join(str(reason).split())  # one line, whatever the cause said
        super().__init__(f"{self.path}: {self.reason}")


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


@dataclass
class ScanMesh:
    """A loaded scan. Exactly one albedo form is set: (uv, texture) or vertex_colors.

    uv follows the OpenGL/trimesh convention: (0, 0) is the bottom-left of ``texture``, i.e.
    texel = texture[round((1 - v) * H - 0.5), round(u * W - 0.5)]. Colours are sRGB uint8 albedo
    (specular and lighting ignored).
    """

    path: Path
    mesh: trimesh.Trimesh  # carries the same visuals, for renderers that want trimesh objects
    vertices: np.ndarray  # V×3 float64, source units
    faces: np.ndarray  # F×3 int64
    uv: np.ndarray | None = None  # V×2 float32
    texture: np.ndarray | None = None  # H×W×3 uint8
    vertex_colors: np.ndarray | None = None  # V×3 uint8
    warnings: list[str] = field(default_factory=list)

    @property
    def textured(self) -> bool:
        return self.texture is not None


# ----------------------------------------------------------------------------- discovery

def _mesh_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTS)


def _param_files(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in PARAM_EXTS)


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
    params = _param_files(scan_dir)
    if len(params) > 1:  # several side files: only the ones named like a body fit count
        params = [p for p in params if _PARAMS_HINT_RE.search(p.stem)]
    cands = [(p, _kind_from_name(p)) for p in params] + [(p, "mesh") for p in body_meshes]
    if len(cands) > 1:
        names = ", ".join(p.name for p, _ in cands)
        return ScanSource(sid, "generic", mesh, error=f"{scan_dir}: ambiguous body files ({names}); keep one")
    if cands:
        return ScanSource(sid, "generic", mesh, cands[0][0], cands[0][1])
    bp = _find_in(body_dirs, sid, ("smplx_param.pkl",), PARAM_EXTS + MESH_EXTS)
    hint = None if bp is None else ("mesh" if bp.suffix.lower() in MESH_EXTS else _kind_from_name(bp))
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
            out.append(ScanSource(d.name, "thuman", obj, bp, "smplx" if bp else None))
        return sorted(out, key=lambda s: s.scan_id)

    # 2K2K keeps fits beside the scans or in a parallel folder next to the scans folder.
    parallel = [root.parent / n for n in ("smplx", "smplx_param", "smplx_params", "smpl_params")]
    for d in _subdirs(root):
        ply = d / f"{d.name}.ply"
        others = [p for p in _mesh_files(d) if p != ply and not _BODY_MESH_RE.match(p.stem)]
        if ply.is_file() and not others:
            jsons = [p for p in d.iterdir() if p.suffix.lower() == ".json"]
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


# ----------------------------------------------------------------------------- loading

def _check_obj_materials(path: Path) -> None:
    """Fail on an mtl or texture the OBJ references but which is missing (trimesh only warns)."""
    try:
        with open(path, "rb") as f:
            head = [ln for ln in f if ln.startswith(b"mtllib")]
    except OSError as e:
        raise ScanError(path, f"unreadable: {e}") from None
    for ln in head:
        name = ln.decode("utf-8", "replace")[len("mtllib"):].strip().replace("\\", "/")
        mtl = path.parent / name
        if not mtl.is_file():
            raise ScanError(path, f"material library {name!r} referenced by the OBJ is missing")
        for raw in mtl.read_text("utf-8", "replace").splitlines():
            parts = raw.strip().split()
            if parts and parts[0].lower() == "map_kd" and len(parts) > 1:
                tex = parts[-1].replace("\\", "/")  # options (-s, -o ...) come before the name
                if not ((mtl.parent / tex).is_file() or (mtl.parent / Path(tex).name).is_file()):
                    raise ScanError(path, f"texture {tex!r} referenced by {mtl.name} is missing")


def _image_rgb(img, factor=None) -> np.ndarray:
    a = np.asarray(img.convert("RGB") if hasattr(img, "convert") else img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    a = a[..., :3]
    if a.dtype != np.uint8:  # float or 16-bit images
        a = np.clip(a.astype(np.float64) / (1.0 if a.max() <= 1.0 else a.max()) * 255, 0, 255)
    a = a.astype(np.uint8)
    if factor is not None:
        f = np.asarray(factor, dtype=np.float64).ravel()[:3]
        f = f / 255.0 if f.max() > 1.0 else f
        if not np.allclose(f, 1.0):
            a = np.clip(a * f, 0, 255).astype(np.uint8)
    return a


def _color_u8(c) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64).ravel()[:3]
    return np.clip(c * 255 if c.max() <= 1.0 else c, 0, 255).astype(np.uint8)


def _albedo(g: trimesh.Trimesh):
    """One geometry's albedo: ('tex', uv, image) | ('col', V×3 uint8) | ('none', grey)."""
    vis = g.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        img, factor = None, None
        if isinstance(mat, trimesh.visual.material.PBRMaterial):
            img, factor = mat.baseColorTexture, mat.baseColorFactor
        elif mat is not None:
            img = getattr(mat, "image", None)  # OBJ map_Kd; Kd/Ks ignored (scan albedo)
            if img is None:
                factor = getattr(mat, "diffuse", None)
        if img is not None and vis.uv is not None and len(vis.uv) == len(g.vertices):
            return "tex", np.asarray(vis.uv, dtype=np.float32), _image_rgb(img, factor)
        if factor is not None:
            return "col", np.tile(_color_u8(factor), (len(g.vertices), 1))
        return "none", None
    if isinstance(vis, trimesh.visual.ColorVisuals):
        if vis.kind == "vertex":
            return "col", np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8)
        if vis.kind == "face":  # average face colours onto vertices (rare in scans)
            fc = np.asarray(vis.face_colors)[:, :3].astype(np.float64)
            acc = np.zeros((len(g.vertices), 3))
            cnt = np.zeros(len(g.vertices))
            np.add.at(acc, g.faces.ravel(), np.repeat(fc, 3, axis=0))
            np.add.at(cnt, g.faces.ravel(), 1)
            return "col", (acc / np.maximum(cnt, 1)[:, None]).astype(np.uint8)
    return "none", None


def _atlas(images: list[np.ndarray]) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """Pack images side by side (top-aligned); returns atlas and (x0, w, h) per image."""
    H = max(im.shape[0] for im in images)
    W = sum(im.shape[1] for im in images)
    atlas = np.zeros((H, W, 3), np.uint8)
    boxes, x = [], 0
    for im in images:
        h, w = im.shape[:2]
        atlas[:h, x:x + w] = im
        boxes.append((x, w, h))
        x += w
    return atlas, boxes


def load_scan_mesh(path: str | Path) -> ScanMesh:
    """Load any trimesh-readable scan as one mesh with a plain albedo; raise ScanError if bad."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(path, "file not found")
    if path.suffix.lower() == ".obj":
        _check_obj_materials(path)
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise ScanError(path, f"unreadable mesh ({type(e).__name__}: {e})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    else:
        geoms = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    geoms = [g for g in geoms if len(g.faces) and len(g.vertices)]
    if not geoms:
        raise ScanError(path, "empty mesh: no triangles")

    warnings: list[str] = []
    albedos = [_albedo(g) for g in geoms]
    verts = np.concatenate([np.asarray(g.vertices, dtype=np.float64) for g in geoms])
    offs = np.cumsum([0] + [len(g.vertices) for g in geoms])
    faces = np.concatenate([np.asarray(g.faces, dtype=np.int64) + o for g, o in zip(geoms, offs)])

    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise ScanError(path, f"{int(bad.sum())} of {len(verts)} vertices are NaN/Inf")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ScanError(path, "faces index missing vertices")
    extent = verts.max(0) - verts.min(0)
    if extent.max() <= 1e-12:
        raise ScanError(path, "degenerate: zero extent (all vertices coincide)")
    tri = verts[faces]
    if not (np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0).any():
        raise ScanError(path, "degenerate: every triangle has zero area")

    uv = texture = colors = None
    kinds = [a[0] for a in albedos]
    if "tex" in kinds:
        # Untextured parts get a solid tile so one texture serves the whole mesh.
        imgs = []
        for a in albedos:
            if a[0] == "tex":
                imgs.append(a[2])
            else:
                c = a[1].mean(0).astype(np.uint8) if a[0] == "col" else np.array(NEUTRAL_GREY, np.uint8)
                imgs.append(np.tile(c, (4, 4, 1)))
                if a[0] == "col":
                    warnings.append("vertex colours beside textured parts were flattened to their mean")
        texture, boxes = _atlas(imgs) if len(imgs) > 1 else (imgs[0], [(0, imgs[0].shape[1], imgs[0].shape[0])])
        H, W = texture.shape[:2]
        uvs = []
        for a, g, (x0, w, h) in zip(albedos, geoms, boxes):
            if a[0] == "tex":
                u = np.asarray(a[1], np.float64)
                # Wrap tiling UVs into the tile: the atlas cannot repeat.
                u = np.where((u < 0) | (u > 1), np.mod(u, 1.0), u) if len(imgs) > 1 else u
            else:
                u = np.full((len(g.vertices), 2), 0.5)
            uu = (x0 + u[:, 0] * w) / W
            vv = 1.0 - (1.0 - u[:, 1]) * h / H  # tiles are top-aligned in image rows
            uvs.append(np.stack([uu, vv], 1))
        uv = np.concatenate(uvs).astype(np.float32)
    elif "col" in kinds:
        colors = np.concatenate([a[1] if a[0] == "col" else np.tile(np.array(NEUTRAL_GREY, np.uint8),
                                                                      (len(g.vertices), 1))
                                 for a, g in zip(albedos, geoms)]).astype(np.uint8)
    else:
        warnings.append("no texture or vertex colours: neutral grey albedo")
        log.warning("%s: no texture or vertex colours, using neutral grey", path)
        colors = np.tile(np.array(NEUTRAL_GREY, np.uint8), (len(verts), 1))

    if texture is not None:
        from PIL import Image
        vis = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.SimpleMaterial(
            image=Image.fromarray(texture)))
    else:
        vis = trimesh.visual.ColorVisuals(vertex_colors=colors)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, visual=vis, process=False)
    return ScanMesh(path=path, mesh=mesh, vertices=verts, faces=faces, uv=uv, texture=texture,
                    vertex_colors=colors, warnings=warnings)
