"""`hcdata labels fuse`: every labelled view's map -> one class per triangle -> all 36 views.

1. vote: each labelled surface pixel votes for its class on its triangle, weighted by how
   squarely the view sees it (|cos| ray/normal); the number of pixels is the projected size.
2. each triangle takes its heaviest class; triangles no labelled view saw take the majority
   of their labelled mesh neighbours, ring by ring (surface.fill_unseen); a triangle the
   views saw but left unlabelled (255) stays unlabelled.
3. the per-triangle labels are drawn into every view through its face_id pass
   (``labels_fused/<view>.png``; class 0 Background off the surface).

``annotation/fusion.json`` records, per labelled view, the share of its labelled surface pixels
the fusion kept; a view far below the others is listed under ``outliers`` and left out of
the final vote (docs/labels.md).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from hcdata import format as fmt
from hcdata import publish
from hcdata.classes import IGNORE
from hcdata.edits import input_digests
from hcdata.renders import load_scan

from .body_surface import open_body_surface
from .consistency import cross_view_consistency
from .labelsets import CLASS_PASSES, FUSED_DIR, check_complete, json_safe, read_set
from .surface import (
    LabelsError,
    face_labels,
    fill_unseen,
    open_surface,
    render_labels,
    seen_faces,
    vote,
)

FUSION_FORMAT = "humancrafter-fusion"
FUSION_VERSION = 1
FUSION_FILE = "fusion.json"
# A view is an outlier when its kept share is this far below the median of the labelled views
# (or 3 robust standard deviations, whichever is larger): one leaked mask costs a view a few
# percent of its pixels; views that agree differ by well under one percent.
OUTLIER_MARGIN = 0.05


def outliers(kept: dict[str, float]) -> list[str]:
    if len(kept) < 3:
        return []
    vals = np.array(list(kept.values()))
    med = float(np.median(vals))
    spread = 1.4826 * float(np.median(np.abs(vals - med)))
    limit = med - max(OUTLIER_MARGIN, 3.0 * spread)
    return sorted(v for v, k in kept.items() if k < limit)


def fuse_maps(surf, maps: dict[str, np.ndarray]) -> tuple[np.ndarray, int]:
    """Per-triangle fused labels (255: none) and how many triangles the fill gave a class.
    Only triangles no labelled view saw are filled: one that every view seeing it left at
    255 stays 255 (the annotator's "unknown" is kept, not guessed)."""
    unseen = ~seen_faces(surf, maps)
    return fill_unseen(surf, face_labels(vote(surf, maps)), fillable=unseen)


def _kept(surf, maps: dict[str, np.ndarray], per_face: np.ndarray) -> dict[str, dict]:
    out = {}
    for v, lab in maps.items():
        sel = (surf.face_ids(v) > 0) & (lab != IGNORE)
        n = int(sel.sum())
        fused = render_labels(surf, per_face, v)
        out[v] = {"labelled_pixels": n, "kept": float((fused[sel] == lab[sel]).mean()) if n else float("nan")}
    return out


def fuse_scan(scan_dir: Path, input_set: str = "labels", consistency: bool = True,
              max_pixels: int | None = None, keep_outliers: bool = False) -> dict:
    """Fuse one scan, write labels_fused/ (all views, replaced whole) and annotation/fusion.json;
    return the fusion.json content. Raises LabelsError naming the file on bad input.

    Outlier views (kept far below the others in a first fusion of all views) are left out of
    the final vote unless ``keep_outliers``: what only they saw is filled from the neighbours."""
    # One fusion of a scan at a time: concurrent runs take turns on the scan's lock (each
    # publishes a whole set; docs/labels.md), a kill leaves the previous set in place.
    with publish.scan_lock(scan_dir, "labels fuse"):
        return _fuse_locked(scan_dir, input_set, consistency, max_pixels, keep_outliers)


def _fuse_locked(scan_dir: Path, input_set: str, consistency: bool, max_pixels: int | None,
                 keep_outliers: bool) -> dict:
    t0 = time.perf_counter()
    scan = load_scan(scan_dir)
    # an entry without scan triangles (an ingested capture) fuses on its body's vertices
    surf = open_surface(scan) if scan.has_scan_passes else open_body_surface(scan)
    maps = read_set(scan, input_set)
    inputs = input_digests(scan.path, input_set) if input_set not in CLASS_PASSES else None
    if not maps:
        raise LabelsError(f"{scan.path / input_set}: no label maps to fuse")
    per_face, n_filled = fuse_maps(surf, maps)
    views = _kept(surf, maps, per_face)
    bad = outliers({v: x["kept"] for v, x in views.items() if x["labelled_pixels"]})
    if bad and not keep_outliers:
        per_face, n_filled = fuse_maps(surf, {v: m for v, m in maps.items() if v not in bad})
        views = _kept(surf, maps, per_face)
    fused = {v: render_labels(surf, per_face, v) for v in scan.view_names}
    if not scan.has_scan_passes:
        fused = {v: surf.finish(v, m, maps.get(v)) for v, m in fused.items()}

    total = sum(x["labelled_pixels"] for x in views.values())
    kept_px = sum(x["kept"] * x["labelled_pixels"] for x in views.values() if x["labelled_pixels"])
    record = {
        "format": FUSION_FORMAT, "version": FUSION_VERSION, "created": fmt.utc_now(),
        "input": input_set, "labelled_views": sorted(maps),
        **({"input_sha256": inputs} if inputs is not None else {}),  # readers tell a stale fusion (hcdata.edits)
        "views": views, "agreement": kept_px / total if total else float("nan"),
        "consistency": (cross_view_consistency(scan, fused, max_pixels=max_pixels)
                        if consistency else None),
        "unseen_faces_filled": n_filled,
        "unlabelled_faces": int((per_face == IGNORE).sum()),
        "outliers": bad, "outliers_voted": bool(keep_outliers or not bad),
        "surface": "scan" if scan.has_scan_passes else "body",
        "seconds": round(time.perf_counter() - t0, 3),
    }
    fusion_path = publish.inside(scan.path, scan.path / "annotation" / FUSION_FILE)
    _publish(scan, fused)
    fmt.atomic_write_json(fusion_path, json_safe(record))
    return record


def _publish(scan, fused: dict[str, np.ndarray]) -> None:
    """Write all maps into a unique temp folder, check the set is complete, then swap it in:
    readers never see a half set (hcdata.publish)."""
    with publish.publishing(scan.path, FUSED_DIR) as tmp:
        for v, img in fused.items():
            fmt.write_png(tmp / f"{v}.png", img)
        check_complete(scan, FUSED_DIR, folder=tmp)
