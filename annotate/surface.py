"""Masks through the scan surface: a mask made in one view becomes prompts for the others.

The mask is lifted with its view's depth and cameras (docs/format.md: OpenCV K, w2c; depth is
camera z) and seen from each target view by backward warping (every covered target pixel is
lifted with its own depth, projected into the source and kept where the source saw the same
surface: the depth test of ``consistency``). What the target gets:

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

from .consistency import DEPTH_TOL, warp_labels
from .engines.base import LONG_SIDE, LOW_RES, resized_shape

MIN_PIXELS = 12  # a projected mask smaller than this gives no prompt (a few grazing pixels)
LOGIT = 10.0


@dataclass
class MaskPrompt:
    points: np.ndarray  # N×2 continuous image coordinates (pixel centres)
    labels: np.ndarray  # N, all 1 (positive)
    mask: np.ndarray  # H×W bool: the source mask where the target sees the same surface
    seen: np.ndarray  # H×W bool: target pixels the source sees
    mask_input: np.ndarray | None  # 256×256 float32 logits in the engine's frame, or None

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
    """Up to n interior-most points of a mask, far from each other (deterministic: ties go to
    the first pixel in raster order)."""
    m = np.ascontiguousarray(mask, np.uint8)
    if int(m.sum()) < min_pixels:
        return np.zeros((0, 2))
    dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    out = []
    for _ in range(n):
        i = int(np.argmax(dist))
        r = float(dist.flat[i])
        if r < 1.0:
            break
        iy, ix = divmod(i, dist.shape[1])
        out.append((ix + 0.5, iy + 0.5))
        cv2.circle(dist, (ix, iy), max(int(np.ceil(2 * r)), 2), 0.0, -1)  # the next one elsewhere
    return np.array(out, np.float64).reshape(-1, 2)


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


def prompt_from_projection(proj: np.ndarray, seen: np.ndarray, family: str, n_points: int = 3,
                           min_pixels: int = MIN_PIXELS) -> MaskPrompt:
    pts = sample_points(proj, n_points, min_pixels)
    return MaskPrompt(pts, np.ones(len(pts), np.float32), proj, seen,
                      mask_input_logits(proj, seen, family) if len(pts) else None)


def propagate_mask(scan, source: str, mask: np.ndarray, targets: list[str] | None = None,
                   tol: float = DEPTH_TOL, family: str = "sam", n_points: int = 3,
                   min_pixels: int = MIN_PIXELS, depth=None) -> dict[str, MaskPrompt]:
    """Prompts for every target view from one view's mask, through the scan surface.

    ``scan``: a :class:`hcdata.renders.RenderedScan`; ``mask``: H×W bool in ``source``;
    ``targets``: default every other camera; ``family``: the engine family ('sam', 'sam2' get a
    mask_input, 'classical' points only); ``depth``: optional ``view -> depth`` (a cache).
    Views that see too little of the mask get an empty prompt (no points).
    """
    depth = depth or scan.surface_depth
    cam = scan.camera(source)
    mask = np.asarray(mask, bool)
    if mask.shape != (cam.height, cam.width):
        raise ValueError(f"mask of shape {mask.shape} for view {source!r} of {cam.height}×{cam.width}")
    src = (cam.K, cam.w2c, depth(source))
    out = {}
    for t in targets if targets is not None else [v for v in scan.view_names if v != source]:
        tc = scan.camera(t)
        proj, seen = project_mask(src, mask, (tc.K, tc.w2c, depth(t)), tol)
        out[t] = prompt_from_projection(proj, seen, family, n_points, min_pixels)
    return out
