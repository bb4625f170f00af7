"""3D-consistent prompting: lift a click with its view's depth, re-project, depth-test.

Visibility rule (docs/annotate.md): a 3D point X is visible in view j when it projects inside
the image in front of the camera and some pixel of the 3×3 neighbourhood of its projection has
rendered depth within ``tol`` of X's camera z. The neighbourhood absorbs the one-pixel
discretization at grazing angles; when only a neighbour passes, the point snaps to that
neighbour's centre so the propagated prompt never lands on the occluder.
"""
from __future__ import annotations

import numpy as np

from hcdata.geometry import invert_rigid, project, transform_points, unproject_depth

# Normalized units (the scan spans [-1, 1]): 0.02 is 1 % of the extent, ~1.7 cm on a 1.7 m
# subject. Depth is stored at 1e-4, so quantization is far below it; a hand in front of the
# torso or a far-side limb is 0.05-0.5 away, far above it.
DEPTH_TOL = 0.02


def lift(K: np.ndarray, w2c: np.ndarray, depth: np.ndarray, x: float, y: float) -> np.ndarray | None:
    """Image point (continuous coordinates) -> world point on the rendered surface, or None."""
    h, w = depth.shape
    ix, iy = int(np.floor(x)), int(np.floor(y))
    if not (0 <= ix < w and 0 <= iy < h) or depth[iy, ix] <= 0:
        return None
    cam = np.linalg.inv(K) @ np.array([x, y, 1.0]) * float(depth[iy, ix])
    return transform_points(invert_rigid(w2c), cam[None])[0]


def visible_at(K: np.ndarray, w2c: np.ndarray, depth: np.ndarray, X: np.ndarray,
               tol: float = DEPTH_TOL) -> tuple[float, float] | None:
    """Where world point X shows in a view (continuous coordinates), or None if occluded/outside."""
    (uv,), (z,) = project(K, w2c, np.asarray(X, np.float64)[None])
    h, w = depth.shape
    if not (z > 0 and np.all(np.isfinite(uv)) and 0 <= uv[0] < w and 0 <= uv[1] < h):
        return None
    ix, iy = int(np.floor(uv[0])), int(np.floor(uv[1]))
    if depth[iy, ix] > 0 and abs(depth[iy, ix] - z) <= tol:
        return float(uv[0]), float(uv[1])
    best, where = tol, None
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            jx, jy = ix + dx, iy + dy
            if 0 <= jx < w and 0 <= jy < h and depth[jy, jx] > 0:
                err = abs(depth[jy, jx] - z)
                if err <= best:
                    best, where = err, (jx + 0.5, jy + 0.5)
    return where


def warp_labels(dst_K, dst_w2c, dst_depth, sources, tol: float = DEPTH_TOL) -> np.ndarray:
    """Labels for the destination view from finished source views (255 where none applies).

    Backward warp, so there are no splat holes: every covered destination pixel is lifted with
    its own depth, projected into each source (in the given order: first valid source wins) and
    kept where the source saw the same surface (depth test) and had a label there.
    ``sources``: iterable of (K, w2c, depth, labels).
    """
    h, w = dst_depth.shape
    out = np.full((h, w), 255, np.uint8)
    world = unproject_depth(dst_K, dst_w2c, dst_depth)
    covered = dst_depth > 0
    pts = world[covered]
    todo = np.ones(len(pts), bool)
    vals = np.full(len(pts), 255, np.uint8)
    for K, w2c, depth, labels in sources:
        if not todo.any():
            break
        uv, z = project(K, w2c, pts)
        sh, sw = depth.shape
        with np.errstate(invalid="ignore"):
            ix = np.floor(uv[:, 0]).astype(np.int64, copy=False)
            iy = np.floor(uv[:, 1]).astype(np.int64, copy=False)
        ok = todo & (z > 0) & np.isfinite(uv).all(1)
        sel = np.flatnonzero(ok)
        ix, iy, zs = ix[sel], iy[sel], z[sel]
        # Same 3×3 rule as visible_at: the centre pixel first, else the closest-depth neighbour.
        best_err = np.full(len(sel), np.inf)
        best_lab = np.full(len(sel), 255, np.uint8)
        for k, (dx, dy) in enumerate([(0, 0)] + [(a, b) for b in (-1, 0, 1) for a in (-1, 0, 1)
                                                  if (a, b) != (0, 0)]):
            jx, jy = ix + dx, iy + dy
            inb = (jx >= 0) & (jx < sw) & (jy >= 0) & (jy < sh)
            jx, jy = np.where(inb, jx, 0), np.where(inb, jy, 0)
            d, lab = depth[jy, jx], labels[jy, jx]
            err = np.where(inb & (d > 0) & (lab != 255), np.abs(d - zs), np.inf) + (k > 0) * 1e-6
            better = err < best_err
            best_err[better], best_lab[better] = err[better], lab[better]
        good = best_err <= tol
        vals[sel[good]] = best_lab[good]
        todo[sel[good]] = False
    out[covered] = vals
    return out
