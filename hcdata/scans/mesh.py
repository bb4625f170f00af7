"""Load one scan mesh into a plain, validated representation: geometry + albedo.

    scan = load_scan_mesh(src.mesh_path)   # ScanMesh: trimesh + plain albedo (uv+texture | colours)
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import trimesh

from .errors import ScanError

log = logging.getLogger(__name__)

NEUTRAL_GREY = (180, 180, 180)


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
                found = [p for p in (mtl.parent / tex, mtl.parent / Path(tex).name) if p.is_file()]
                if not found:
                    raise ScanError(path, f"texture {tex!r} referenced by {mtl.name} is missing")
                _check_image(path, found[0])


def _check_image(path: Path, image: Path) -> None:
    """Decode the texture fully: trimesh drops one it cannot read and the scan renders white."""
    from PIL import Image
    try:
        with Image.open(image) as im:
            im.load()  # PIL raises on truncated data here (LOAD_TRUNCATED_IMAGES is off)
    except Exception as e:  # PIL raises several types for broken files
        raise ScanError(path, f"texture {image.name} is corrupt or truncated ({type(e).__name__}: {e})") from None


class _ScanFolderResolver(trimesh.resolvers.FilePathResolver):
    """Assets (mtl, textures) named inside the scan folder, followed through symlinks. trimesh 5
    refuses an asset whose *resolved* path leaves the folder, so a scan whose files are symlinks
    (a common way to assemble a dataset folder) silently lost its textures; the name itself is
    still checked: no absolute path, no '..'."""

    def absolute(self, name: str) -> Path:
        rel = PurePosixPath(name.strip().replace("\\", "/"))
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"{name!r} names a file outside the scan folder")
        return Path(self.parent) / rel


def _read_obj(path: Path):
    """trimesh.load, but an OBJ that is not UTF-8 (a Latin-1 comment or name) is read as Latin-1
    instead of failing on trimesh's optional charset_normalizer import; None = load normally."""
    raw = path.read_bytes()
    try:
        raw.decode("utf-8")
        return None
    except UnicodeDecodeError:
        pass
    import io
    text = raw.decode("latin-1").encode("utf-8")
    return trimesh.load(io.BytesIO(text), file_type="obj", process=False, resolver=_ScanFolderResolver(path))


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


def _no_triangles(path: Path, loaded) -> str:
    """Why a mesh file gave no triangles: an empty file, bytes that are no mesh at all (random
    data read by a lenient loader: no OBJ line in it), or a mesh without faces."""
    size = path.stat().st_size
    if size == 0:
        return "empty file (0 bytes)"
    if path.suffix.lower() == ".obj":
        head = path.read_bytes()[:1 << 20]
        text = sum(32 <= b < 127 or b in (9, 10, 13) for b in head) / max(len(head), 1)
        lines = [ln.split(None, 1)[0] for ln in head.splitlines() if ln.strip()]
        n_v, n_f = lines.count(b"v"), lines.count(b"f")
        if n_v == 0 and n_f == 0:
            if text < 0.9:  # random bytes, a binary file named .obj: trimesh reads them as nothing
                return f"not a readable OBJ mesh: {size} bytes of binary data, no vertex (v) or face (f) line"
            return "empty mesh: an OBJ without vertex (v) or face (f) lines"
        if n_f == 0:
            return f"empty mesh: {n_v} vertices and no faces (no f lines)"
    n_v = sum(len(getattr(g, "vertices", ())) for g in (loaded.dump(concatenate=False)
                                                        if isinstance(loaded, trimesh.Scene) else [loaded]))
    return f"empty mesh: no triangles ({n_v} vertices)" if n_v else "not a readable mesh: no vertices, no triangles"


def load_scan_mesh(path: str | Path) -> ScanMesh:
    """Load any trimesh-readable scan as one mesh with a plain albedo; raise ScanError if bad."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(path, "file not found")
    if path.suffix.lower() == ".obj":
        _check_obj_materials(path)
    try:
        loaded = _read_obj(path) if path.suffix.lower() == ".obj" else None
        if loaded is None:
            loaded = trimesh.load(path, process=False, resolver=_ScanFolderResolver(path))
    except Exception as e:  # trimesh raises many types for broken files
        raise ScanError(path, f"unreadable mesh ({type(e).__name__}: {e})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    else:
        geoms = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    geoms = [g for g in geoms if len(g.faces) and len(g.vertices)]
    if not geoms:
        raise ScanError(path, _no_triangles(path, loaded))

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
