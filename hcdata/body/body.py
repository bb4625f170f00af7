"""The ``Body`` value: vertices, faces, per-vertex part labels and aiming joints, whatever it
came from (hcdata.body.load builds it); the per-topology tables; the scan-to-body distance.

    body = body.transformed(norm.matrix)             # same normalization as the scan
    d = scan_to_body_distance(scan_vertices_normalized, body)   # median/p95/max + misaligned
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from hcdata.classes import CLASS_ID
from hcdata.geometry import sample_triangles
from hcdata.scans import ScanError

DATA_DIR = Path(__file__).resolve().parent / "data"
TOPOLOGY = {6890: "smpl", 10475: "smplx", 13718: "anny"}  # vertex count -> topology
# Vertex groups (hcdata/body/data/regions_<kind>.npy) whose centroids give the aiming joints.
REGION = {"other": 0, "head": 1, "neck": 2, "chest": 3, "pelvis": 4}
AIM_JOINTS = ("pelvis", "chest", "neck", "head")
BODY_CLASSES = tuple(CLASS_ID[n] for n in (
    "Face_Neck", "Torso", "Left_Upper_Arm", "Right_Upper_Arm", "Left_Lower_Arm", "Right_Lower_Arm",
    "Left_Hand", "Right_Hand", "Left_Upper_Leg", "Right_Upper_Leg", "Left_Lower_Leg",
    "Right_Lower_Leg", "Left_Foot", "Right_Foot"))
# A fit is flagged misaligned when the scan sits this far from it (fractions of the body size).
MISALIGNED_MEDIAN = 0.025
MISALIGNED_P95 = 0.08


class BodyError(ScanError):
    """A bad body file (wrong topology, bad params, missing model files)."""


@dataclass
class Body:
    kind: str  # 'smpl' | 'smplx' | 'mesh'  (topology: see ``topology``)
    vertices: np.ndarray  # V×3 float64, source units (or normalized after ``transformed``)
    faces: np.ndarray  # F×3 int64
    parts: np.ndarray  # V uint8 Sapiens class ids
    joints: dict[str, np.ndarray]  # at least pelvis, chest, neck, head; parametric adds skel_*
    topology: str = ""  # 'smpl' | 'smplx'
    source: Path | None = None
    info: dict = field(default_factory=dict)

    @property
    def size(self) -> float:
        """Largest bounding-box extent: the height for a standing body (T-pose: ~ arm span)."""
        return float(np.ptp(self.vertices, axis=0).max())

    def transformed(self, T: np.ndarray) -> "Body":
        """The same body under a 4×4 affine (e.g. Normalization.matrix); parts unchanged."""
        T = np.asarray(T, dtype=np.float64)
        f = lambda p: np.asarray(p, np.float64) @ T[:3, :3].T + T[:3, 3]  # noqa: E731
        return replace(self, vertices=f(self.vertices),
                       joints={k: f(v[None])[0] for k, v in self.joints.items()})

    def to_npz_dict(self) -> dict:
        """The arrays of docs/format.md's body.npz."""
        return {"vertices": self.vertices.astype(np.float32), "faces": self.faces.astype(np.int32),
                "parts": self.parts.astype(np.uint8), "kind": np.array(self.kind)}


# ----------------------------------------------------------------------------- tables

@lru_cache(maxsize=None)
def part_table(topology: str) -> np.ndarray:
    """Per-vertex Sapiens class ids for a topology (geometric rules, tools/make_part_tables.py)."""
    t = np.load(DATA_DIR / f"parts_{topology}.npy")
    t.setflags(write=False)
    return t


@lru_cache(maxsize=None)
def region_table(topology: str) -> np.ndarray:
    t = np.load(DATA_DIR / f"regions_{topology}.npy")
    t.setflags(write=False)
    return t


def aim_joints(vertices: np.ndarray, topology: str) -> dict[str, np.ndarray]:
    """pelvis/chest/neck/head = centroids of fixed vertex groups: valid in any pose and units."""
    reg = region_table(topology)
    return {name: vertices[reg == REGION[name]].mean(0) for name in AIM_JOINTS}


# ----------------------------------------------------------------------------- construction

def body_from_vertices(vertices: np.ndarray, faces: np.ndarray, kind: str, path=None,
                       parts: np.ndarray | None = None) -> Body:
    v = np.asarray(vertices, np.float64)
    topo = TOPOLOGY.get(len(v))
    if topo is None:
        raise BodyError(path or "<vertices>", f"{len(v)} vertices: a body mesh needs SMPL (6890), "
                                               f"SMPL-X (10475) or Anny (13718) topology")
    if not np.isfinite(v).all():
        raise BodyError(path or "<vertices>", "body vertices contain NaN/Inf")
    if np.ptp(v, axis=0).max() <= 0:
        raise BodyError(path or "<vertices>", "degenerate body: zero extent")
    f = np.asarray(faces, np.int64)
    if len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise BodyError(path or "<vertices>", "body mesh has no valid faces")
    p = part_table(topo).copy() if parts is None else np.asarray(parts, np.uint8)
    return Body(kind=kind, vertices=v, faces=f, parts=p, joints=aim_joints(v, topo), topology=topo,
                source=Path(path) if path else None)


# ----------------------------------------------------------------------------- alignment

def _sample_surface(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    idx, w = sample_triangles(v, f, n, rng)
    return np.einsum("nk,nkd->nd", w, np.asarray(v, np.float64)[f][idx])


def scan_to_body_distance(scan_vertices: np.ndarray, body: Body, n_samples: int = 200_000,
                          max_scan_points: int = 200_000, seed: int = 0) -> dict:
    """Distances from scan vertices to the body surface, in the inputs' units.

    The surface is approximated by ``n_samples`` area-uniform points plus the body vertices
    (spacing ~3 mm on a 1.7 m body, so distances are over-estimated by about that much); at most
    ``max_scan_points`` scan vertices (a fixed random subset) are measured. ``misaligned`` is set
    when median > 2.5 % or p95 > 8 % of the body size (largest bbox extent).
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pts = np.asarray(scan_vertices, np.float64)
    if len(pts) > max_scan_points:
        pts = pts[rng.choice(len(pts), max_scan_points, replace=False)]
    surf = np.concatenate([_sample_surface(body.vertices, body.faces, n_samples, rng), body.vertices])
    d, _ = cKDTree(surf).query(pts, k=1)
    med, p95, mx = (float(x) for x in (np.median(d), np.percentile(d, 95), d.max()))
    size = body.size
    return {"median": med, "p95": p95, "max": mx,
            "misaligned": bool(med > MISALIGNED_MEDIAN * size or p95 > MISALIGNED_P95 * size)}
