"""Score one label set against another: coverage, pixel accuracy, mIoU, per-class IoU.

Evaluated pixels are those the reference labels (ref != 255). A prediction of 255 there is a
miss: it lowers coverage and accuracy and counts as a false negative of the reference class.
IoU_c = TP / (TP + FP + FN); mIoU is the mean over classes present in the reference or the
prediction on the evaluated pixels (Background included, as in the Sapiens protocol).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from hcdata.classes import CLASS_NAMES, IGNORE, NUM_CLASSES

MISS = NUM_CLASSES  # confusion column for "unlabelled in the prediction"


def confusion(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(NUM_CLASSES, NUM_CLASSES + 1) int64: rows reference class, columns predicted class
    (last column: unlabelled), over the pixels the reference labels."""
    if pred.shape != ref.shape:
        raise ValueError(f"label maps differ in shape: {pred.shape} vs {ref.shape}")
    sel = ref != IGNORE
    r = ref[sel].astype(np.int64)
    p = pred[sel].astype(np.int64)
    p[p == IGNORE] = MISS
    if (r >= NUM_CLASSES).any() or (p > MISS).any():
        raise ValueError(f"class ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
    return np.bincount(r * (MISS + 1) + p, minlength=NUM_CLASSES * (MISS + 1)).reshape(NUM_CLASSES, MISS + 1)


def scores_from_confusion(conf: np.ndarray) -> dict:
    total = int(conf.sum())
    tp = np.diag(conf[:, :NUM_CLASSES]).astype(np.float64)
    ref_n = conf.sum(axis=1).astype(np.float64)
    pred_n = conf[:, :NUM_CLASSES].sum(axis=0).astype(np.float64)
    union = ref_n + pred_n - tp
    present = union > 0
    iou = {CLASS_NAMES[c]: float(tp[c] / union[c]) for c in np.flatnonzero(present)}
    return {
        "pixels": total,
        "coverage": float(1.0 - conf[:, MISS].sum() / total) if total else float("nan"),
        "accuracy": float(tp.sum() / total) if total else float("nan"),
        "miou": float(np.mean(list(iou.values()))) if iou else float("nan"),
        "per_class_iou": iou,
    }


def _pairs(pred, ref) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    if isinstance(pred, Mapping):
        return [(pred[v], ref[v]) for v in sorted(set(pred) & set(ref))]
    if isinstance(pred, np.ndarray) and pred.ndim == 2:
        return [(pred, ref)]
    return list(zip(pred, ref))


def set_confusion(pred, ref) -> np.ndarray:
    """Summed confusion over views: dicts view -> map (common views), lists, or two maps."""
    conf = np.zeros((NUM_CLASSES, MISS + 1), np.int64)
    for p, r in _pairs(pred, ref):
        conf += confusion(p, r)
    return conf


def score_sets(pred, ref) -> dict:
    """Scores of ``pred`` against ``ref`` (see module doc) plus the confusion itself."""
    conf = set_confusion(pred, ref)
    return {**scores_from_confusion(conf), "confusion": conf}


SCORES_FORMAT = "humancrafter-label-scores"
SCORES_VERSION = 1
SCORES_FILE = "scores.json"


def score_scan(scan_dir, sets: list[str], against: list[str], max_pixels: int | None = None) -> dict:
    """Consistency of every available set in ``sets`` and its scores against every available
    reference in ``against``; writes ``annotation/scores.json`` (sets not found are left out).
    Returns {"scan_id", "sets": {name: {"consistency", "views", "against": {ref: scores}}},
    "confusion": {(name, ref): matrix}}."""
    from pathlib import Path

    from hcdata import format as fmt
    from hcdata.renders import load_scan

    from .consistency import cross_view_consistency
    from .labelsets import available, json_safe, read_set

    scan = load_scan(scan_dir)
    refs = {r: read_set(scan, r) for r in against if available(scan, r)}
    out, confs = {}, {}
    for name in sets:
        if not available(scan, name):
            continue
        maps = refs[name] if name in refs else read_set(scan, name)  # a set that is also a reference: read once
        entry = {"consistency": cross_view_consistency(scan, maps, max_pixels=max_pixels),
                 "views": len(maps), "against": {}}
        for r, ref in refs.items():
            if r == name:
                continue
            s = score_sets(maps, ref)
            confs[(name, r)] = s.pop("confusion")
            entry["against"][r] = s
        out[name] = entry
    record = {"format": SCORES_FORMAT, "version": SCORES_VERSION, "created": fmt.utc_now(), "sets": out}
    from hcdata.publish import inside

    fmt.atomic_write_json(inside(scan.path, Path(scan.path) / "annotation" / SCORES_FILE), json_safe(record))
    return {"scan_id": scan.scan_id, "sets": out, "confusion": confs}
