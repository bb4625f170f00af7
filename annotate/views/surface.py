"""Masks through the scan surface: a mask made in one view becomes prompts for the others.

The geometry is hcdata.labels.surface.propagate_mask, the one implementation: the mask's
triangles (the face_id pass) drawn in each target. Renders without a face_id pass (made before
it existed, and the tests' ray-cast toy scene) fall back to depth: the mask is lifted with its
view's depth and cameras (docs/format.md: OpenCV K, w2c; depth is camera z) and seen from each
target view by backward warping (every covered target pixel is lifted with its own depth,
projected into the source and kept where the source saw the same surface: the depth test of
``consistency``). What the target gets:

* ``mask``: the projected mask (the part of the object both views see), H×W bool;
* ``seen``: the target pixels the source sees at all (inside or outside the mask);
* ``points``: up to ``n_points`` positive prompts on the projected mask, each the interior-most
  pixel (distance-transform maximum) left after the earlier ones took their neighbourhood;
* ``mask_input``: the projected mask as SAM's 256×256 mask prompt (logits +10 on the mask,
  -10 where the source saw something else, 0 where it saw nothing), for engines that take one.

:func:`propagate_mask` is a plain function of (scan, source view, mask): benchmarks call it
headless; the annotator calls it through its per-view pixel cache.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hcdata.labels.surface import open_surface
from hcdata.labels.surface import propagate_mask as _propagate_faces
from hcdata.labels.surface import sample_points as _sample_points

from annotate.views.consistency import DEPTH_TOL, warp_labels
from annotate.engines.base import LONG_SIDE, LOW_RES, resized_shape

MIN_PIXELS = 12  # a projected mask smaller than this gives no prompt (a few grazing pixels)
LOGIT = 10.0


@dataclass
class MaskPrompt:
    points: np.ndarray  # N×2 continuous image coordinates (pixel centres)
    labels: np.ndarray  # N, all 1 (positive)
    mask: np.ndarray  # H×W bool: the source mask where the target sees the same surface
    seen: np.ndarray | None  # H×W bool: target pixels the source sees (None once cached)
    mask_input: np.ndarray | None  # 256×256 float32 logits in the engine's frame, or None
    box: np.ndarray | None = None  # (x0, y0, x1, y1) around the mask, for SAM/SAM2 (pixel edges)

    @property
    def empty(self) -> bool:
        return len(self.points) == 0


def project_mask(src, mask: np.ndarray, dst, tol: float = DEPTH_TOL) -> tuple[np.ndarray, np.ndarray]:
    """(projected mask, seen) in the destination view. ``src`` / ``dst``: (K, w2c, depth)."""
    K, w2c, depth = src
    lab = np.where(mask & (depth > 0), 1, 0).astype(np.uint8)
    dK, dw2c, ddepth = dst
    warped = warp_labels(dK, dw2c, ddepth, [(K, w2c, depth, lab)], tol)
    return warped == 1, warped != 255


def sample_points(mask: np.ndarray, n: int = 3, min_pixels: int = MIN_PIXELS) -> np.ndarray:
    """Up to n interior-most points of a mask, far from each other (hcdata.labels.surface's rule)."""
    return _sample_points(mask, n, min_pixels)


def scan_surface(scan):
    """The scan's triangles when it has a face_id pass (the triangle path), else None (depth)."""
    return open_surface(scan) if "face_id" in scan.passes and scan.surface_faces is not None else None


def project(scan, source: str, mask: np.ndarray, targets: list[str], tol: float = DEPTH_TOL,
            depth=None, surf=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(projected mask, seen) per target: through the triangles with ``surf`` (scan_surface),
    else through depth (``depth``: optional view -> depth map cache)."""
    if surf is not None:
        r = _propagate_faces(scan, source, np.asarray(mask, bool), list(targets), n_points=0, surf=surf)
        return {t: (r[t]["mask"], r[t]["seen"]) for t in targets}
    depth = depth or scan.surface_depth  # a capture has no scan depth: the body's inside the mask
    cam = scan.camera(source)
    src = (cam.K, cam.w2c, depth(source))
    out = {}
    for t in targets:
        tc = scan.camera(t)
        out[t] = project_mask(src, mask, (tc.K, tc.w2c, depth(t)), tol)
    return out


def mask_input_logits(mask: np.ndarray, seen: np.ndarray, family: str) -> np.ndarray | None:
    """A mask as SAM's low-res mask prompt: the 256² grid over the encoder's 1024 frame (SAM:
    the image resized by its long side, padded bottom/right; SAM2: stretched), sampled at cell
    centres. None for engines without a mask prompt."""
    if family not in ("sam", "sam2"):
        return None
    h, w = mask.shape
    rh, rw = resized_shape(h, w) if family == "sam" else (LONG_SIDE, LONG_SIDE)
    c = (np.arange(LOW_RES) * 4.0 + 2.0)  # cell centres in the 1024 frame
    xs = np.floor(c * w / rw).astype(np.int64)
    ys = np.floor(c * h / rh).astype(np.int64)
    inside = (xs[None, :] < w) & (ys[:, None] < h)
    xs, ys = np.minimum(xs, w - 1), np.minimum(ys, h - 1)
    m, s = mask[np.ix_(ys, xs)], seen[np.ix_(ys, xs)]
    out = np.where(m, LOGIT, np.where(s, -LOGIT, 0.0)).astype(np.float32)
    out[~inside] = -LOGIT  # padding: never the object
    return out


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """(x0, y0, x1, y1) continuous coordinates of the pixel edges around a mask (None if empty)."""
    ys = np.flatnonzero(mask.any(1))
    xs = np.flatnonzero(mask.any(0))
    if not len(ys):
        return None
    return np.array([xs[0], ys[0], xs[-1] + 1, ys[-1] + 1], np.float64)


def prompt_from_projection(proj: np.ndarray, seen: np.ndarray, family: str, n_points: int = 3,
                           min_pixels: int = MIN_PIXELS) -> MaskPrompt:
    """A projected mask as a prompt. SAM/SAM2: the interior-most point, the mask's box and the
    mask as ``mask_input`` (measured best: docs/label_effort.md, "How a lifted mask prompts
    SAM"); engines without box and mask prompts (classical): up to ``n_points`` points."""
    sam = family in ("sam", "sam2")
    pts = sample_points(proj, 1 if sam else n_points, min_pixels)
    return MaskPrompt(pts, np.ones(len(pts), np.float32), proj, seen,
                      mask_input_logits(proj, seen, family) if len(pts) else None,
                      mask_box(proj) if sam and len(pts) else None)


def propagate_mask(scan, source: str, mask: np.ndarray, targets: list[str] | None = None,
                   tol: float = DEPTH_TOL, family: str = "sam", n_points: int = 3,
                   min_pixels: int = MIN_PIXELS, depth=None, surf="auto") -> dict[str, MaskPrompt]:
    """Prompts for every target view from one view's mask, through the scan surface.

    ``scan``: a :class:`hcdata.renders.RenderedScan`; ``mask``: H×W bool in ``source``;
    ``targets``: default every other camera; ``family``: the engine family ('sam', 'sam2' get a
    mask_input, 'classical' points only); ``depth``: optional ``view -> depth`` (a cache);
    ``surf``: a ScanSurface (or None for the depth path; "auto": the triangles when rendered).
    Views that see too little of the mask get an empty prompt (no points).
    """
    depth = depth or scan.surface_depth
    cam = scan.camera(source)
    mask = np.asarray(mask, bool)
    if mask.shape != (cam.height, cam.width):
        raise ValueError(f"mask of shape {mask.shape} for view {source!r} of {cam.height}×{cam.width}")
    surf = scan_surface(scan) if isinstance(surf, str) else surf
    targets = targets if targets is not None else [v for v in scan.view_names if v != source]
    proj = project(scan, source, mask, targets, tol, depth, surf)
    return {t: prompt_from_projection(proj[t][0], proj[t][1], family, n_points, min_pixels)
            for t in targets}
