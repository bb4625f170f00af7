"""Label fusion through the body for entries without scan triangles (ingested captures,
docs/ingest.md): the body's vertices carry the labels.

A pixel where the body lies inside the person's mask (``RenderedScan.surface_depth``) is lifted
to 3D through its body depth and assigned the nearest body vertex; the vertices then play the
part the scan's triangles play for a rendered scan (same interface as
:class:`hcdata.labels.surface.ScanSurface`: ``face_ids`` = vertex index + 1, 0 = none), so the
vote, the fill over mesh neighbours and the render back are the very ones of ``fuse``. Pixels in
the mask the body does not cover (loose clothing, hair) get no fused class (255), except in a
labelled view, which keeps its own labels there.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from hcdata import format as fmt
from hcdata.classes import IGNORE
from hcdata.geometry import unproject_depth
from hcdata.renders import RenderedScan

from .surface import LabelsError, view_weights


@dataclass
class BodySurface:
    scan: RenderedScan
    vertices: np.ndarray  # V×3 normalized body vertices (body.npz)
    faces: np.ndarray  # F×3
    _ids: dict = field(default_factory=dict, repr=False)

    @property
    def n_faces(self) -> int:  # the label carriers: body vertices
        return len(self.vertices)

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.vertices)

    def face_ids(self, view: str) -> np.ndarray:
        """H×W int32 nearest body vertex + 1 where the body lies inside the mask, else 0."""
        if view not in self._ids:
            cam = self.scan.camera(view)
            d = self.scan.surface_depth(view)
            ids = np.zeros(d.shape, np.int32)
            on = d > 0
            if on.any():
                pts = unproject_depth(cam.K, cam.w2c, d)[on]
                ids[on] = self._tree.query(pts, k=1)[1].astype(np.int32) + 1
            self._ids[view] = ids
        return self._ids[view]

    def pixel_weights(self, view: str) -> np.ndarray:
        """|cos(ray, body normal)| (floored) where a vertex was assigned, 0 elsewhere."""
        return view_weights(self.scan, view, self.face_ids(view), "body_normal")

    @cached_property
    def adjacency(self) -> sparse.csr_matrix:
        """V×V: vertices sharing a body triangle edge, no self loops."""
        f = self.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = self.n_faces
        adj = sparse.csr_matrix((np.ones(len(e), np.float32), (e[:, 0], e[:, 1])), shape=(n, n))
        adj = ((adj + adj.T) > 0).astype(np.float32).tocsr()
        adj.setdiag(0)
        adj.eliminate_zeros()
        return adj

    def finish(self, view: str, fused: np.ndarray, own: np.ndarray | None) -> np.ndarray:
        """A fused map for a capture view: 0 off the mask, 255 in the mask off the body (the
        labelled view's own class there)."""
        out = fused.copy()
        inside = self.scan.read(view, "alpha") > 0
        off_body = inside & (self.face_ids(view) == 0)
        out[off_body] = IGNORE if own is None else own[off_body]
        out[~inside] = 0
        return out


def open_body_surface(scan: RenderedScan) -> BodySurface:
    body = scan.body
    if body is None:
        raise LabelsError(f"{scan.path / fmt.BODY_FILE}: missing: an entry without scan triangles needs its body "
                          "to fuse labels on")
    for p in ("alpha", "body_depth", "body_normal"):
        if p not in scan.passes:
            raise LabelsError(f"{scan.path / fmt.META_FILE}: no {p} pass: cannot fuse through the body")
    v, f = np.asarray(body["vertices"], np.float64), np.asarray(body["faces"], np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.max() >= len(v):
        raise LabelsError(f"{scan.path / fmt.BODY_FILE}: vertices V×3 and faces F×3 within them expected")
    return BodySurface(scan, v, f)
