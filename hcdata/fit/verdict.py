"""Which part of a fit is off: the words `hcdata fit` puts in a refusal and in the report.

    off = far_scan_parts(scan_vertices, body, limit)   # [(part name, share of the scan, p95)]
    why = refusal(dist, limits, kp_error_mm, off, mm)   # one line
    rep["stages"] = stage_summary(res.trace, mm)

Two ways a fit goes wrong: a limb of the body misses its keypoints (the keypoint distance per
limb says which), or part of the scan lies far off the body (a held child, a long coat, a limb
fitted elsewhere): each far scan point is given the body part nearest to it.
"""
from __future__ import annotations

import numpy as np

from hcdata.classes import CLASS_NAMES

from .keypoints import COCO

# The limb whose pose decides where each COCO keypoint lands.
LIMB = {"nose": "head", "left_eye": "head", "right_eye": "head", "left_ear": "head", "right_ear": "head",
        "left_shoulder": "left shoulder", "right_shoulder": "right shoulder",
        "left_elbow": "left upper arm", "right_elbow": "right upper arm",
        "left_wrist": "left forearm", "right_wrist": "right forearm", "left_hip": "left hip",
        "right_hip": "right hip", "left_knee": "left thigh", "right_knee": "right thigh",
        "left_ankle": "left shin", "right_ankle": "right shin"}
KP_OFF_MM = 80.0  # a limb whose keypoints are this far from the body's (mm at 1.75 m) is named


def limb_errors(kp_error_mm: dict) -> list[tuple[str, float]]:
    """[(limb, worst keypoint distance mm)], worst first."""
    worst = {}
    for n, e in kp_error_mm.items():
        if e is not None and np.isfinite(e):
            worst[LIMB[n]] = max(worst.get(LIMB[n], 0.0), float(e))
    return sorted(worst.items(), key=lambda x: -x[1])


def far_scan_parts(scan_vertices: np.ndarray, body, limit: float, max_points: int = 50_000,
                   seed: int = 0) -> list[tuple[str, float, float]]:
    """Scan points farther than ``limit`` from the body vertices, grouped by the body part
    nearest each: [(part, share of all scan points, p95 distance of that group)], largest first."""
    from scipy.spatial import cKDTree

    pts = np.asarray(scan_vertices, np.float64)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    d, i = cKDTree(body.vertices).query(pts, k=1)
    far = d > limit
    parts = np.asarray(body.parts)[i[far]]
    out = []
    for p in np.unique(parts):
        sel = d[far][parts == p]
        out.append((CLASS_NAMES[int(p)].replace("_", " ").lower(), float(len(sel) / len(pts)),
                    float(np.percentile(sel, 95))))
    return sorted(out, key=lambda x: -x[1])


def refusal(dist: dict, limits: dict, kp_error_mm: dict, off: list, mm: float) -> str:
    """One line: the failing numbers (mm at 1.75 m), then which limb / part is off."""
    bad = [f"{k} {dist[k] * mm:.0f} mm (limit {limits[k] * mm:.0f})" for k in ("median", "p95")
           if dist[k] > limits[k]]
    why = [f"{limb} keypoints {e:.0f} mm from the body's" for limb, e in limb_errors(kp_error_mm)[:2]
           if e >= KP_OFF_MM]
    if off:
        part, share, p95 = off[0]
        why.append(f"{100 * share:.0f} % of the scan lies off the body, most of it by the {part} "
                   f"(p95 {p95 * mm:.0f} mm)")
    return (f"fit rejected: scan-to-body {', '.join(bad)} at 1.75 m" + (f"; {'; '.join(why)}" if why else ""))


def stage_summary(trace: list, mm: float) -> list[dict]:
    """The fitter's stages (FitResult.trace) for the report: loss, median and worst keypoint."""
    out = []
    for st in trace:
        e = np.asarray(st["kp_error"], float) * mm
        ok = np.isfinite(e)
        k = int(np.nanargmax(np.where(ok, e, -1.0)))
        out.append({"stage": st["stage"], "loss": float(st["loss"]),
                    "keypoint_median_mm": round(float(np.median(e[ok])), 1) if ok.any() else None,
                    "worst": f"{LIMB[COCO[k]]} ({COCO[k]}) {e[k]:.0f} mm" if ok.any() else None})
    return out
