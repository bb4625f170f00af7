"""Synthetic humans (hcdata.synth) in other poses, for the fit tests and bench/bench_fit.py.

    h = make_human(seed); pose_human(h, "walking")   # scan and true body moved alike

The synthetic scan shares its vertices with its true body (clothes are offsets along normals),
so one articulated deformation of both keeps the ground truth exact. Segments rotate about joint
pivots found from the part table (hip, knee, shoulder), blended over a few rings of neighbours.
Poses: ``a_pose`` (synth's own), ``arms_down``, ``walking``, ``seated``.
"""
from __future__ import annotations

import numpy as np

from hcdata.classes import CLASS_ID as C

POSES = ("a_pose", "arms_down", "walking", "seated")


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _weights(parts, faces, classes, iters=3):
    from hcdata.synth.humans import _smooth

    return _smooth(np.isin(parts, classes).astype(np.float64), faces, iters)


def _apply(arrs, w, pivot, R):
    for v in arrs:
        d = v - pivot
        moved = d @ R.T + pivot
        v[:] = v + w[:, None] * (moved - v)


def pose_human(h: dict, pose: str) -> dict:
    """Pose ``h`` (from hcdata.synth.make_human) in place; returns it."""
    if pose not in POSES:
        raise ValueError(f"pose {pose!r}: one of {POSES}")
    if pose == "a_pose":
        return h
    parts, f = h["body_parts"], h["faces"]
    u = h["units"]
    arrs = [h["body_vertices"], h["scan_vertices"]]
    bv = h["body_vertices"]
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        ul, ll, ft = (C[f"{side}_{p}"] for p in ("Upper_Leg", "Lower_Leg", "Foot"))
        ua, la, hd = (C[f"{side}_{p}"] for p in ("Upper_Arm", "Lower_Arm", "Hand"))
        up = bv[parts == ul]
        hip = np.array([np.median(up[:, 0]), up[:, 1].max() - 0.06 * u, np.median(up[:, 2])])
        knee_band = up[up[:, 1] < up[:, 1].min() + 0.03 * u]
        knee = knee_band.mean(0)
        arm = bv[parts == ua]
        shoulder = arm[np.argsort(-sign * -arm[:, 0])[:20]].mean(0)  # innermost upper-arm points
        if pose == "arms_down":
            _apply(arrs, _weights(parts, f, [ua, la, hd]), shoulder, _rot("z", sign * np.radians(25)))
        elif pose == "walking":
            a = np.radians(22 if side == "Left" else -18)
            _apply(arrs, _weights(parts, f, [ul, ll, ft]), hip, _rot("x", -a))
            _apply(arrs, _weights(parts, f, [ua, la, hd]), shoulder, _rot("x", a))
        elif pose == "seated":
            _apply(arrs, _weights(parts, f, [ll, ft]), knee, _rot("x", np.radians(80)))
            _apply(arrs, _weights(parts, f, [ul, ll, ft]), hip, _rot("x", -np.radians(80)))
    return h
