"""Ground-truth class labels a scan brings with it, as one Sapiens id per scan triangle.

A scan folder may hold, beside its mesh, ``<mesh stem>.labels.npy`` or ``gt_parts.npy``
(what ``hcdata synth`` writes): a 1-D uint8 array of Sapiens class ids (0..27, 255 = unknown),
either one per vertex of the mesh file (in file order) or one per triangle (in file order: for an
OBJ, the order of its ``f`` lines, polygons fanned into triangles — the loader regroups faces by
material, so they are matched back by their corners' exact positions).
Per-vertex labels become per-triangle labels by the rule of :func:`faces_from_vertex_labels`
(majority of the three corners), so the ``gt_labels`` pass is an exact per-triangle lookup on
the renderer's triangle ids, like every other pass (docs/format.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hcdata.classes import IGNORE, NUM_CLASSES
from hcdata.scans import ScanError

GT_NAMES = ("{stem}.labels.npy", "gt_parts.npy")


def find_gt_file(mesh_path: Path) -> Path | None:
    """The ground-truth labels file beside a scan mesh, or None. Two candidates is an error."""
    mesh_path = Path(mesh_path)
    found = [p for p in (mesh_path.with_name(n.format(stem=mesh_path.stem)) for n in GT_NAMES) if p.is_file()]
    if len(found) > 1:
        raise ScanError(found[0], f"ambiguous ground truth: both {found[0].name} and {found[1].name}; keep one")
    return found[0] if found else None


def faces_from_vertex_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-triangle label from corner labels: the label two or three corners share; when all
    three differ, the first corner's (the face's first vertex)."""
    c = vertex_labels[faces]
    out = c[:, 0].copy()
    out[c[:, 1] == c[:, 2]] = c[c[:, 1] == c[:, 2], 1]  # corners 1 and 2 agree (0 may too)
    return out


def _file_vertices(mesh_path: Path) -> np.ndarray:
    """Vertex positions in file order, for files whose loader splits vertices (OBJ with UVs)."""
    try:
        if mesh_path.suffix.lower() != ".obj":
            import trimesh

            return np.asarray(trimesh.load(mesh_path, process=False, force="mesh").vertices, np.float64)
        rows = [ln.split()[1:4] for ln in mesh_path.read_text(errors="replace").splitlines()
                if ln.startswith("v ")]
        return np.array(rows, np.float64).reshape(-1, 3)
    except Exception as e:  # trimesh raises many types for broken files
        raise ScanError(mesh_path, f"cannot read its vertices to match labels ({type(e).__name__}: {e})") from None


def load_face_labels(gt_path: Path, mesh_path: Path, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """F uint8 per-triangle ids for the loaded mesh (``vertices``/``faces`` as hcdata.scans
    loaded them: an OBJ with UVs has its vertices split along seams). Raises ScanError."""
    gt_path, mesh_path = Path(gt_path), Path(mesh_path)
    try:
        lab = np.load(gt_path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ScanError(gt_path, f"unreadable labels ({e})") from None
    if lab.ndim != 1 or lab.dtype.kind not in "ui":
        raise ScanError(gt_path, f"labels must be a 1-D integer array, got {lab.dtype}{list(lab.shape)}")
    if ((lab >= NUM_CLASSES) & (lab != IGNORE)).any() or (lab < 0).any():
        raise ScanError(gt_path, f"labels outside 0..{NUM_CLASSES - 1} and {IGNORE}")
    lab = lab.astype(np.uint8)
    n_file = len(vertices)
    if len(lab) != len(vertices) and len(lab) != len(faces):
        n_file = len(_file_vertices(mesh_path))
    if len(lab) == len(faces) and len(lab) == n_file:
        raise ScanError(gt_path, f"{len(lab)} labels: as many vertices as faces, cannot tell which")
    if len(lab) == len(faces):
        return _in_loaded_order(lab, gt_path, mesh_path, vertices, faces)
    if len(lab) == len(vertices):
        return faces_from_vertex_labels(lab, faces)
    if len(lab) == n_file:
        # Loaded vertices are copies of file vertices: map them back by exact position.
        keys = _row_view(_file_vertices(mesh_path))
        order = np.argsort(keys, kind="stable")  # equal positions: the first file vertex wins
        query = _row_view(vertices)
        pos = np.clip(np.searchsorted(keys[order], query), 0, len(keys) - 1)
        if not (keys[order][pos] == query).all():
            raise ScanError(gt_path, "per-vertex labels do not match the mesh file's vertices")
        return faces_from_vertex_labels(lab[order[pos]], faces)
    raise ScanError(gt_path, f"{len(lab)} labels for a mesh of {n_file} vertices and {len(faces)} faces")


def _obj_file_triangles(mesh_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(file vertices, T×3 corner indices) of an OBJ in the order of its ``f`` lines, each polygon
    fanned (0, i, i+1) as trimesh does; negative (relative) indices resolved."""
    verts, tris = [], []
    try:
        for ln in mesh_path.read_text(errors="replace").splitlines():
            if ln.startswith("v "):
                verts.append(ln.split()[1:4])
            elif ln.startswith("f "):
                idx = [int(t.split("/", 1)[0]) for t in ln.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
        return np.array(verts, np.float64).reshape(-1, 3), np.array(tris, np.int64).reshape(-1, 3)
    except ValueError as e:
        raise ScanError(mesh_path, f"cannot read its faces to match labels ({e})") from None


def _triangle_keys(corners: np.ndarray) -> np.ndarray:
    """One comparable key per triangle from its T×3×3 corner positions, whatever the corner order."""
    c = np.ascontiguousarray(corners, np.float64)
    rows = _row_view(c.reshape(-1, 3)).reshape(-1, 3)
    c = np.take_along_axis(c, np.argsort(rows, axis=1)[..., None], axis=1)
    return _row_view(np.ascontiguousarray(c.reshape(-1, 9)))


def _in_loaded_order(lab: np.ndarray, gt_path: Path, mesh_path: Path, vertices: np.ndarray,
                     faces: np.ndarray) -> np.ndarray:
    """Per-triangle labels given in file order, in the loader's triangle order. Only OBJ files
    are regrouped by the loader (by material); other formats keep their order."""
    if mesh_path.suffix.lower() != ".obj":
        return lab
    fv, ft = _obj_file_triangles(mesh_path)
    if len(ft) != len(lab) or (len(ft) and (ft.min() < 0 or ft.max() >= len(fv))):
        raise ScanError(gt_path, f"{len(lab)} per-triangle labels, but {mesh_path.name} has {len(ft)} triangles")
    keys = _triangle_keys(fv[ft])
    order = np.argsort(keys, kind="stable")  # the same triangle twice: the first f line wins
    query = _triangle_keys(np.asarray(vertices, np.float64)[faces])
    pos = np.clip(np.searchsorted(keys[order], query), 0, max(len(keys) - 1, 0))
    if not (keys[order][pos] == query).all():
        raise ScanError(gt_path, "per-triangle labels do not match the mesh file's triangles")
    return lab[order[pos]]


def _row_view(a: np.ndarray) -> np.ndarray:
    """Rows of a float64 N×3 array as one comparable void scalar each (exact bytes)."""
    a = np.ascontiguousarray(a, np.float64)
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel()
