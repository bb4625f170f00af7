"""Ground-truth class labels a scan brings with it, as one Sapiens id per scan triangle.

A scan folder may hold, beside its mesh, ``<mesh stem>.labels.npy`` or ``gt_parts.npy``
(what ``hcdata synth`` writes): a 1-D uint8 array of Sapiens class ids (0..27, 255 = unknown),
either one per vertex of the mesh file (in file order) or one per triangle (in file order).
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
        return lab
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


def _row_view(a: np.ndarray) -> np.ndarray:
    """Rows of a float64 N×3 array as one comparable void scalar each (exact bytes)."""
    a = np.ascontiguousarray(a, np.float64)
    return a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel()
