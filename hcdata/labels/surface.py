"""Labels on the scan surface: lift a view's label map onto the triangles, vote, fill, render back.

Everything goes through the ``face_id`` pass (triangle index + 1 per pixel, from the same GL draw
as every other pass), so a label lifted from one view lands on exactly the triangles that view
saw, and a per-triangle label renders into any view without resampling.

    surf = open_surface(load_scan("renders/0001"))
    votes = vote(surf, {"full_000": labels})           # F × 28 weighted votes
    face = fill_unseen(surf, face_labels(votes))[0]    # one class per triangle (255 = none)
    img = render_labels(surf, face, "full_018")        # H × W uint8
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
from scipy import sparse

from hcdata import format as fmt
from hcdata.classes import IGNORE, NUM_CLASSES
from hcdata.geometry import pixel_rays
from hcdata.renders import RenderedScan

# A pixel's vote weighs |cos| of the angle between its ray and the surface normal, floored so
# that a triangle only ever seen at grazing angles still gets a (small) say.
MIN_WEIGHT = 0.05



def view_weights(scan, view: str, ids: np.ndarray, normal_pass: str) -> np.ndarray:
    """H×W float32 vote weight of a view: |cos(ray, normal)| from the world-space normal pass
    ``normal_pass`` where ``ids`` > 0 (floored at MIN_WEIGHT: grazing pixels still vote), 0
    elsewhere."""
    cam = scan.camera(view)
    rays = pixel_rays(cam.K, cam.width, cam.height) @ cam.w2c[:3, :3]  # camera -> world dirs
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    cos = np.abs(np.einsum("hwc,hwc->hw", rays, scan.read(view, normal_pass)))
    return np.where(ids > 0, np.maximum(cos, MIN_WEIGHT), 0.0).astype(np.float32)

class LabelsError(ValueError):
    """A scan or label file that label fusion cannot use (one line naming the file)."""


@dataclass
class ScanSurface:
    """The triangles of one rendered scan as seen through its face_id pass."""

    scan: RenderedScan
    faces: np.ndarray  # F×3 welded triangles (surface.npz)
    _ids: dict = field(default_factory=dict, repr=False)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def face_ids(self, view: str) -> np.ndarray:
        """H×W int32 triangle index + 1 (0 = background), checked against the triangle count."""
        if view not in self._ids:
            ids = self.scan.read(view, "face_id")
            if ids.max(initial=0) > self.n_faces:
                raise LabelsError(f"{fmt.pass_path(self.scan.path, 'face_id', view)}: triangle id "
                                  f"{int(ids.max())} beyond the scan's {self.n_faces} triangles")
            self._ids[view] = ids
        return self._ids[view]

    def pixel_weights(self, view: str) -> np.ndarray:
        """H×W float32 vote weight: |cos(ray, normal)| on the surface (floored), 0 off it."""
        ids = self.face_ids(view)
        if "normal" not in self.scan.passes:
            return (ids > 0).astype(np.float32)
        return view_weights(self.scan, view, ids, "normal")

    @cached_property
    def adjacency(self) -> sparse.csr_matrix:
        """F×F: triangles sharing a welded corner (an edge or a vertex), no self loops."""
        f = self.n_faces
        rows = np.repeat(np.arange(f), 3)
        inc = sparse.csr_matrix((np.ones(3 * f, np.float32), (rows, self.faces.reshape(-1))),
                                shape=(f, int(self.faces.max()) + 1))
        adj = (inc @ inc.T).tocsr()
        adj.setdiag(0)
        adj.eliminate_zeros()
        adj.data[:] = 1.0
        return adj


def open_surface(scan: RenderedScan) -> ScanSurface:
    if "face_id" not in scan.passes:
        raise LabelsError(f"{scan.path / fmt.META_FILE}: no face_id pass (rendered before it "
                          "existed): re-render the scan with hcdata render --force")
    faces = scan.surface_faces
    if faces is None:
        raise LabelsError(f"{scan.path / fmt.SURFACE_FILE}: missing (re-render the scan)")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.min() < 0:
        raise LabelsError(f"{scan.path / fmt.SURFACE_FILE}: faces must be F×3 non-negative ids")
    return ScanSurface(scan, faces.astype(np.int64))


def check_label_map(path, lab: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if lab.dtype != np.uint8 or lab.shape != shape:
        raise LabelsError(f"{path}: {lab.dtype}{list(lab.shape)}, expected uint8{list(shape)}")
    bad = (lab >= NUM_CLASSES) & (lab != IGNORE)
    if bad.any():
        raise LabelsError(f"{path}: class ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
    return lab


def vote(surf: ScanSurface, maps: dict[str, np.ndarray]) -> np.ndarray:
    """F × NUM_CLASSES float64 votes: every labelled surface pixel adds its weight to its
    triangle's class (255 ignored). Projected size counts through the number of pixels."""
    votes = np.zeros(surf.n_faces * NUM_CLASSES, np.float64)
    for view, lab in maps.items():
        ids = surf.face_ids(view)
        sel = (ids > 0) & (lab != IGNORE)
        key = (ids[sel].astype(np.int64) - 1) * NUM_CLASSES + lab[sel]
        votes += np.bincount(key, weights=surf.pixel_weights(view)[sel], minlength=len(votes))
    return votes.reshape(surf.n_faces, NUM_CLASSES)


def seen_faces(surf: ScanSurface, views) -> np.ndarray:
    """F bool: triangles that hold a pixel centre in any of ``views``."""
    seen = np.zeros(surf.n_faces + 1, bool)
    for v in views:
        seen[surf.face_ids(v)] = True
    return seen[1:]


def face_labels(votes: np.ndarray) -> np.ndarray:
    """F uint8: the class with the largest vote, 255 where no vote."""
    out = np.argmax(votes, axis=1).astype(np.uint8)
    out[votes.max(axis=1) <= 0] = IGNORE
    return out


def fill_unseen(surf: ScanSurface, labels: np.ndarray, max_rounds: int = 10000,
                fillable: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Give every unlabelled triangle (among ``fillable``, default all) the majority class of
    its labelled neighbours, ring by ring, until nothing changes; returns (labels, number of
    triangles filled). Triangles in a mesh component without any label stay 255."""
    labels = labels.copy()
    adj = surf.adjacency
    filled = 0
    for _ in range(max_rounds):
        todo = np.flatnonzero((labels == IGNORE) if fillable is None else (labels == IGNORE) & fillable)
        known = np.flatnonzero(labels != IGNORE)
        if len(todo) == 0 or len(known) == 0:
            break
        onehot = sparse.csr_matrix((np.ones(len(known)), (known, labels[known].astype(np.int64))),
                                   shape=(surf.n_faces, NUM_CLASSES))
        counts = (adj[todo] @ onehot).toarray()
        has = counts.max(axis=1) > 0
        if not has.any():
            break
        labels[todo[has]] = np.argmax(counts[has], axis=1).astype(np.uint8)
        filled += int(has.sum())
    return labels, filled


def render_labels(surf: ScanSurface, labels: np.ndarray, view: str, background: int = 0) -> np.ndarray:
    """Per-triangle labels -> H×W uint8 for one view; ``background`` where no surface."""
    table = np.concatenate([[background], labels]).astype(np.uint8)
    return table[surf.face_ids(view)]


def propagate_mask(scan: RenderedScan, view: str, mask: np.ndarray, targets: list[str] | None = None,
                   n_points: int = 3, min_share: float = 0.5, rings: int = 2,
                   surf: ScanSurface | None = None, min_pixels: int = 1) -> dict[str, dict]:
    """A mask in one view -> the triangles it covers -> their mask and prompt points in each target.

    The one implementation of "carry a mask to other views" (annotate's lifted masks and the
    effort bench call it). A triangle is taken when at least ``min_share`` of its pixels in
    ``view`` are in the mask (its per-triangle vote). Triangles too small to hold a pixel centre
    in ``view`` take the majority of their neighbours for up to ``rings`` rings (so a closer
    target view gets no holes); what ``view`` did not see at all stays out. Per target:
    ``{"mask": H×W bool, "seen": H×W bool (target pixels on triangles ``view`` saw, in the mask
    or not), "points": k×2 float (x, y) pixel centres}``; points are :func:`sample_points` of
    the mask (the first the interior-most pixel). ``surf``: an open ScanSurface to reuse (its
    per-view ids are cached). The points are deterministic.
    """
    surf = surf if surf is not None else open_surface(scan)
    ids = surf.face_ids(view)
    if mask.shape != ids.shape:
        raise LabelsError(f"mask {list(mask.shape)} does not match view {view!r} {list(ids.shape)}")
    on = ids > 0
    total = np.bincount(ids[on], minlength=surf.n_faces + 1)
    inside = np.bincount(ids[on & mask.astype(bool)], minlength=surf.n_faces + 1)
    lab = np.where(total[1:] > 0, (inside[1:] >= min_share * total[1:]).astype(np.uint8), IGNORE)
    if rings > 0 and inside.any():
        lab = fill_unseen(surf, lab.astype(np.uint8), max_rounds=rings)[0]
    take = np.concatenate([[False], lab == 1])
    seen = np.concatenate([[False], lab != IGNORE])
    out = {}
    for t in (scan.view_names if targets is None else targets):
        tid = surf.face_ids(t)
        m = take[tid]
        out[t] = {"mask": m, "seen": seen[tid], "points": sample_points(m, n_points, min_pixels)}
    return out


def sample_points(mask: np.ndarray, n: int = 3, min_pixels: int = 1) -> np.ndarray:
    """Up to n interior-most points of a mask, far from each other: each the distance-transform
    maximum (the region padded by one pixel so the border counts) of what the earlier ones left
    (each clears twice its own depth around it); when that leaves fewer than n, the rest are
    the next interior-most pixels 2 px apart. k×2 (x, y) pixel centres. Deterministic (ties:
    first in raster order)."""
    m = np.ascontiguousarray(mask, np.uint8)
    if n <= 0 or int(m.sum()) < max(min_pixels, 1):
        return np.zeros((0, 2), np.float64)
    dist0 = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    out = []
    for clear in ("far", "near"):
        dist = dist0.copy()
        for ix, iy in out:
            cv2.circle(dist, (int(ix), int(iy)), 2, 0.0, -1)
        while len(out) < n:
            i = int(np.argmax(dist))
            r = float(dist.flat[i])
            if r < 1.0:
                break
            iy, ix = divmod(i, dist.shape[1])
            out.append((ix + 0.5, iy + 0.5))
            rad = max(int(np.ceil(2 * r)), 2) if clear == "far" else 2
            cv2.circle(dist, (ix, iy), rad, 0.0, -1)  # the next one elsewhere
    return np.array(out, np.float64).reshape(-1, 2)
