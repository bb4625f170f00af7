"""The JSON the UI draws from: a view's state, the scan overview, review (disagreement) data.

Label maps and masks travel as base64 of zlib-compressed raw uint8 (exact; ~4 KB instead of
350 KB of base64 for 512², and 3× cheaper to make). Every name in these payloads comes from a
validated scan (``hcdata.renders.load_scan`` refuses unsafe ids and view names) and the page
inserts all of it as text.
"""
from __future__ import annotations

import base64
import zlib
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata.classes import CLASS_NAMES, IGNORE, PALETTE

from annotate.views import consistency
from annotate.state.prompts import DEFAULT_CARRY
from annotate.views.propagation import _view_cos

FUSED_DIR = "labels_fused"  # written by `hcdata labels fuse`: same encoding as labels/
FUSION_FILE = "fusion.json"
MAX_REGIONS = 64


def pack(arr: np.ndarray) -> str:
    return base64.b64encode(zlib.compress(np.ascontiguousarray(arr, np.uint8).tobytes(), 1)).decode("ascii")


def labelled_share(ann, view: str, fresh: bool = True) -> float | None:
    """Share of the scan mask's pixels with a class (not 255): the overview's progress.

    ``fresh=False`` never composes: a view whose labels are being recomputed (after a propagated
    click) reports its last known share, so a click's reply waits for its own view only."""
    if not fresh and not ann.has_labels(view):
        return ann.last_share.get(view)
    alpha = ann.pixels(view)["alpha"]
    lab = ann.labels(view)
    share = round(float(((lab != IGNORE) & alpha).sum() / max(int(alpha.sum()), 1)), 4)
    ann.last_share[view] = share
    return share


def unlabelled_regions(ann, view: str) -> list[dict]:
    """Connected unlabelled parts of the scan mask, largest first: the "next unlabelled" key."""
    todo = ((ann.labels(view) == IGNORE) & ann.pixels(view)["alpha"]).astype(np.uint8)
    n, _comp, stats, cent = cv2.connectedComponentsWithStats(todo, connectivity=8)
    regions = [{"x": int(stats[i, 0]), "y": int(stats[i, 1]), "w": int(stats[i, 2]),
                "h": int(stats[i, 3]), "n": int(stats[i, 4]),
                "cx": float(cent[i, 0] + 0.5), "cy": float(cent[i, 1] + 0.5)} for i in range(1, n)]
    regions.sort(key=lambda r: (-r["n"], r["y"], r["x"]))
    return regions[:MAX_REGIONS]


def view_summary(ann, v: str, fresh: bool = True) -> dict:
    vs = ann.state["views"][v]
    return {"done": vs["done"], "points": len(vs["points"]), "labelled": labelled_share(ann, v, fresh)}


def view_state(ann, view: str) -> dict:
    """What the UI needs to draw one view."""
    ann.focus(view)  # the background encoder takes this view (then its neighbours) next
    with ann.lock:
        lab = ann.labels(view)
        vs = ann.state["views"][view]
        objects = [{"key": k, "class": c, "choice": i, "n": n} for k, c, _m, i, n in ann.mask_crops(view)]
        cam = ann.scan.camera(view)
        undo, redo = ann.history.count(view)
        return {
            "view": view, "width": cam.width, "height": cam.height,
            "points": vs["points"], "strokes": len(vs["strokes"]), "done": vs["done"],
            "prior_from": vs["prior_from"], "objects": objects,
            "labels": pack(lab), "undo": undo, "redo": redo,
            "unlabelled": unlabelled_regions(ann, view), "encoded": ann.encoded(view),
            "views": {v: view_summary(ann, v, fresh=v == view) for v in ann.views},
        }


def read_fused(ann, view: str) -> np.ndarray | None:
    """labels_fused/<view>.png when `hcdata labels fuse` wrote one that fits this view."""
    p = ann.scan_dir / FUSED_DIR / f"{view}.png"
    if not p.is_file():
        return None
    img = fmt.read_png(p)
    cam = ann.scan.camera(view)
    if img.dtype != np.uint8 or img.shape != (cam.height, cam.width):
        raise fmt.FormatError(f"{p}: expected uint8 {cam.height}×{cam.width} class ids, got "
                              f"{img.dtype} {img.shape}")
    return img


def cross_view_labels(ann, view: str) -> np.ndarray:
    """Without fused labels: the other views' labels warped into this one (closest first)."""
    px = ann.pixels(view)
    cam = px["cam"]
    others = sorted((v for v in ann.views if v != view),
                    key=lambda s: -_view_cos(cam, ann.scan.camera(s)))
    sources = [(ann.scan.camera(s).K, ann.scan.camera(s).w2c, ann.pixels(s)["depth"], ann.labels(s))
               for s in others]
    return consistency.warp_labels(cam.K, cam.w2c, px["depth"], sources, ann.depth_tol)


def disagreement(ann, view: str) -> dict:
    """Where the view's labels differ from the fused labels (or, before fusion, from the other
    views): both labelled, different class. Share = disagreeing / compared pixels."""
    with ann.lock:
        fused = read_fused(ann, view)
        source = FUSED_DIR
        if fused is None:
            fused, source = cross_view_labels(ann, view), "other views"
        lab = ann.labels(view)
        alpha = ann.pixels(view)["alpha"]
    compared = alpha & (lab != IGNORE) & (fused != IGNORE)
    dis = compared & (lab != fused)
    return {"source": source, "mask": dis, "fused": fused, "compared": int(compared.sum()),
            "disagree": int(dis.sum()), "share": float(dis.sum() / max(int(compared.sum()), 1))}


def review_state(ann, view: str) -> dict:
    d = disagreement(ann, view)
    return {"view": view, "source": d["source"], "share": round(d["share"], 5),
            "disagree": d["disagree"], "compared": d["compared"],
            "mask": pack(d["mask"]), "fused": pack(d["fused"])}


def session_info(ann) -> dict:
    return {
        "scan_id": ann.scan.scan_id, "engine": ann.engine.describe(),
        "views": [{"name": v, "width": ann.scan.camera(v).width,
                   "height": ann.scan.camera(v).height, "tier": ann.scan.camera(v).tier,
                   "azimuth_deg": ann.scan.camera(v).azimuth_deg,
                   "done": ann.state["views"][v]["done"]} for v in ann.views],
        "classes": [{"id": i, "name": n, "color": PALETTE[i].tolist()}
                    for i, n in enumerate(CLASS_NAMES)],
        "progress": ann.progress, "prior": ann.use_prior, "depth_tol": ann.depth_tol,
        "fused": (Path(ann.scan_dir) / FUSED_DIR).is_dir(),
        "defaults": {"carry": DEFAULT_CARRY},  # the UI's checkboxes start from the session's default
    }
