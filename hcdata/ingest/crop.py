"""Square crops of a photo for the three tiers, with the exact intrinsics of the cropped view.

A crop is an integer box [x0, x0 + side) × [y0, y0 + side) of photo pixels resized to
``size``×``size``. With pixel centres at +0.5 (hcdata/geometry.py) and cv2.resize's pixel-edge
mapping, a photo coordinate p maps to (p − x0)·size/side, so K' = A·K with
A = [[s, 0, −s·x0], [0, s, −s·y0], [0, 0, 1]], s = size / side. Parts of the box outside the
photo are black (alpha 0).

Framing (the same tiers as the render rig, docs/rig.md):
- ``full``: the mask's bounding box, squared and widened by ``margin`` on every side; the view is
  left out when the person touches the photo border (cut off) or is shorter than
  ``min_person`` × size photo pixels (too small).
- ``upper`` / ``face``: centred on the body's chest / head joint, side = 2 · half_height ·
  subject height · f / z (what the rig frames at that joint's depth); left out when the joint is
  behind the camera or outside the photo, or when less than half the box lies inside the photo.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hcdata import geometry


@dataclass(frozen=True)
class Crop:
    x0: int
    y0: int
    side: int

    def K(self, K_photo: np.ndarray, size: int) -> np.ndarray:
        s = size / self.side
        A = np.array([[s, 0.0, -s * self.x0], [0.0, s, -s * self.y0], [0.0, 0.0, 1.0]])
        return A @ np.asarray(K_photo, np.float64)

    def inside_fraction(self, width: int, height: int) -> float:
        w = max(0, min(self.x0 + self.side, width) - max(self.x0, 0))
        h = max(0, min(self.y0 + self.side, height) - max(self.y0, 0))
        return w * h / float(self.side * self.side)

    def to_json(self) -> list[int]:
        return [self.x0, self.y0, self.side]


def square_around(cx: float, cy: float, side: float) -> Crop:
    """The integer square of side ceil(side) whose centre is nearest (cx, cy) (continuous coords)."""
    n = max(1, int(math.ceil(side - 1e-9)))
    return Crop(int(round(cx - n / 2.0)), int(round(cy - n / 2.0)), n)


def cut(img: np.ndarray, crop: Crop, size: int, interpolation: int | None = None) -> np.ndarray:
    """The crop of ``img`` resized to size×size (zeros outside the photo)."""
    h, w = img.shape[:2]
    x0, y0, n = crop.x0, crop.y0, crop.side
    ax, ay, bx, by = max(x0, 0), max(y0, 0), min(x0 + n, w), min(y0 + n, h)
    if (ax, ay, bx, by) == (x0, y0, x0 + n, y0 + n):
        region = img[y0:y0 + n, x0:x0 + n]
    else:
        region = np.zeros((n, n) + img.shape[2:], img.dtype)
        if bx > ax and by > ay:
            region[ay - y0:by - y0, ax - x0:bx - x0] = img[ay:by, ax:bx]
    if interpolation is None:
        interpolation = cv2.INTER_AREA if n >= size else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(region), (size, size), interpolation=interpolation)


@dataclass(frozen=True)
class TierFrame:
    name: str
    target: str | None  # joint for upper/face; None = the mask (full)
    half_height: float = 0.0


def frame_full(mask: np.ndarray, size: int, margin: float, min_person: float) -> tuple[Crop | None, str]:
    """(crop, "") or (None, reason) for the full-body view of one photo."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))  # the mask's box
    if len(cols) == 0:
        return None, "no person in the mask"
    h, w = mask.shape
    if cols[0] == 0 or rows[0] == 0 or cols[-1] == w - 1 or rows[-1] == h - 1:
        return None, "person cut off by the photo border"
    x_lo, x_hi, y_lo, y_hi = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
    extent = max(x_hi - x_lo, y_hi - y_lo)
    if extent < min_person * size:
        return None, f"person too small ({extent} px, need {int(math.ceil(min_person * size))})"
    return square_around((x_lo + x_hi) / 2.0, (y_lo + y_hi) / 2.0, extent * (1.0 + 2.0 * margin)), ""


def frame_joint(K: np.ndarray, w2c: np.ndarray, joint: np.ndarray, subject_h: float, half_height: float,
                width: int, height: int) -> tuple[Crop | None, str]:
    """(crop, "") or (None, reason) for a view centred on ``joint`` (same world as ``w2c``)."""
    uv, z = geometry.project(K, w2c, np.asarray(joint, np.float64)[None])
    if z[0] <= 0:
        return None, "target joint behind the camera"
    u, v = uv[0]
    if not (0 <= u < width and 0 <= v < height):
        return None, "target joint outside the photo"
    side = 2.0 * half_height * subject_h * 0.5 * (K[0, 0] + K[1, 1]) / z[0]
    crop = square_around(u, v, side)
    if crop.inside_fraction(width, height) < 0.5:
        return None, "less than half of the crop inside the photo"
    return crop, ""
