"""Load the body prior from a pre-fitted body mesh or from fitted SMPL/SMPL-X params.

    body = load_body(src.body_path, kind_hint=src.body_kind_hint, model_dir=args.body_models)

``--no-body`` means callers pass ``None`` wherever a Body is expected. docs/body.md has the rules.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hcdata.scans import MESH_EXTS

from .body import Body, BodyError, body_from_vertices


# ----------------------------------------------------------------------------- mesh bodies

def read_obj_vertices_faces(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """OBJ ``v`` and ``f`` lines in file order (trimesh would split vertices on UV seams)."""
    verts, faces = [], []
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as fh:
            for ln in fh:
                if ln.startswith("v "):
                    verts.append(ln.split()[1:4])
                elif ln.startswith("f "):
                    idx = [int(t.split("/")[0]) for t in ln.split()[1:]]
                    for k in range(1, len(idx) - 1):  # fan-triangulate polygons
                        faces.append((idx[0], idx[k], idx[k + 1]))
    except (OSError, ValueError) as e:
        raise BodyError(path, f"unreadable OBJ ({e})") from None
    try:
        v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    except ValueError as e:
        raise BodyError(path, f"bad vertex line ({e})") from None
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    f = np.where(f < 0, f + len(v), f - 1)  # OBJ: 1-based, negative = relative to the end
    return v, f


def _read_mesh_vertices(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if path.suffix.lower() == ".obj":
        return read_obj_vertices_faces(path)
    import trimesh

    try:
        m = trimesh.load(path, process=False, force="mesh")
    except Exception as e:
        raise BodyError(path, f"unreadable body mesh ({type(e).__name__}: {e})") from None
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def load_body_mesh(path: str | Path) -> Body:
    """A pre-fitted SMPL / SMPL-X topology mesh in any pose and units; the count decides."""
    path = Path(path)
    if not path.is_file():
        raise BodyError(path, "body file not found")
    v, f = _read_mesh_vertices(path)
    return body_from_vertices(v, f, "mesh", path)


# ----------------------------------------------------------------------------- dispatch

def load_body(path: str | Path, kind_hint: str | None = None, model_dir: str | Path | None = None,
              gender: str | None = None, flat_hand_mean: bool = False) -> Body:
    """Body from a body mesh or from fitted params (+ user model files in ``model_dir``)."""
    path = Path(path)
    if not path.is_file():
        raise BodyError(path, "body file not found")
    if kind_hint == "mesh" or path.suffix.lower() in MESH_EXTS:
        return load_body_mesh(path)
    if model_dir is None:
        raise BodyError(path, "fitted body params need the SMPL/SMPL-X model files: pass --body-models "
                              "DIR (or use a body mesh, or --no-body)")
    from .model import body_from_params  # lazy: model files are the rarer path

    return body_from_params(path, Path(model_dir), kind_hint=kind_hint, gender=gender,
                            flat_hand_mean=flat_hand_mean)


# ----------------------------------------------------------------------------- provenance

def body_origin(path: str | Path | None) -> dict:
    """Where a scan's body came from: {"origin": "none" | "supplied" | "hcdata fit", ...}; a fitted
    body adds the model, its version and the hcdata version from the fit report beside it."""
    import json

    from hcdata.scans.discover import FIT_BODY_FILE, FIT_REPORT_FILE

    if path is None:
        return {"origin": "none"}
    path = Path(path)
    if path.name != FIT_BODY_FILE:
        return {"origin": "supplied"}
    try:
        rep = json.loads((path.parent / FIT_REPORT_FILE).read_text())
    except (OSError, ValueError):
        rep = {}
    return {"origin": "hcdata fit", "model": rep.get("model"), "model_version": rep.get("model_version"),
            "fit_tool_version": (rep.get("tool") or {}).get("version")}
