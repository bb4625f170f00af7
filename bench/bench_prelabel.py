"""Pre-label sources scored against ground truth on fresh synthetic humans.

    python bench/bench_prelabel.py                 # seeds 11..16, one human each, 128², 36 views
    python bench/bench_prelabel.py --seeds 1-6 --size 128 --views full
    python bench/bench_prelabel.py --renders DIR   # rendered scans with a body and gt_labels

With --renders (scans rendered with a body, e.g. devdata fitted by `hcdata fit`, and a
`gt_labels` pass): the zero-click chain `annotate --auto` -> `labels fuse` is run in memory for
two priors: "stored" (the `prior` pass the scan was rendered with) and "now" (garment_prior of
this tree, recomputed from the scan mesh and the renders' body.npz, timed). Each prior's label
maps are fused over all views through the face_id pass (hcdata.labels.fuse.fuse_maps) and the
fused labels scored against gt_labels: mIoU per scan, per-class IoU, the five largest
confusions (true -> predicted, pixels) and the fusion agreement (share of labelled pixels whose
fused class is the view's own). --subdivide N also times the prior on each scan subdivided
1..N times (the cost on dense scans).

Renders N synthetic humans (hcdata synth: ground truth is their gt_parts.npy, rendered as the
gt_labels pass), then scores each pre-label source over every chosen view: the body prior
(what `annotate --auto` gave before: the body part under each pixel) and the garment-aware
prior (the `prior` pass). mIoU is the mean over classes present in ground truth or prediction
(a plain numpy confusion matrix over the 28 classes; pixels whose ground truth is 255 are left
out, a predicted 255 counts as a miss). "fg" is the same over foreground classes only
(Background excluded), the harder number.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

from hcdata.classes import CLASS_NAMES, IGNORE, NUM_CLASSES, body_prior_labels  # noqa: E402


def confusion(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(NUM_CLASSES+1)² counts, rows = ground truth, columns = prediction (last = 255)."""
    keep = gt != IGNORE
    p = np.where(pred[keep] < NUM_CLASSES, pred[keep], NUM_CLASSES).astype(np.int64)
    g = gt[keep].astype(np.int64)
    return np.bincount(g * (NUM_CLASSES + 1) + p, minlength=(NUM_CLASSES + 1) ** 2).reshape(
        NUM_CLASSES + 1, NUM_CLASSES + 1)


def iou_table(cm: np.ndarray) -> dict[str, float]:
    """Per-class IoU for classes present in ground truth or prediction."""
    tp = np.diag(cm)[:NUM_CLASSES]
    gt_n = cm[:NUM_CLASSES].sum(1)
    pr_n = cm[:, :NUM_CLASSES].sum(0)
    union = gt_n + pr_n - tp
    return {CLASS_NAMES[c]: float(tp[c] / union[c]) for c in range(NUM_CLASSES) if union[c] > 0}


def miou(table: dict[str, float], foreground: bool = False) -> float:
    vals = [v for k, v in table.items() if not (foreground and k == "Background")]
    return float(np.mean(vals)) if vals else float("nan")


def parse_seeds(s: str) -> list[int]:
    if "-" in s:
        a, b = s.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in s.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="11-16", help="synthetic seeds, e.g. 11-16 or 3,5,9")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", default="all", help="all | full (the full-body tier)")
    ap.add_argument("--work", type=Path, default=None, help="keep renders here (default: a temp folder, removed)")
    ap.add_argument("--fit-error", type=float, default=0.0,
                    help="mm: move the body off the true one by a smooth random field along its normals "
                         "(a fitted SMPL-X is never exact); 0 = the exact body")
    ap.add_argument("--renders", type=Path, default=None,
                    help="score rendered scans (body + gt_labels) instead of synthetic humans")
    ap.add_argument("--scans", default="", help="with --renders: comma-separated scan ids (default all)")
    ap.add_argument("--subdivide", type=int, default=0,
                    help="with --renders: also time the prior on each scan subdivided 1..N times (x4 triangles each)")
    args = ap.parse_args()
    if args.renders is not None:
        from bench_prelabel_renders import run_renders

        run_renders(args)
        return
    if args.work is None:
        with tempfile.TemporaryDirectory(prefix="bench_prelabel_") as tmp:
            args.work = Path(tmp)
            run(args)
    else:
        run(args)


def perturb_body(h: dict, fit_error_mm: float, seed: int) -> None:
    """Offset the body mesh along its normals by a smooth field of RMS ``fit_error_mm``."""
    from hcdata.synth.humans import _normals, _smooth

    rng = np.random.default_rng(10_000 + seed)
    v = h["body_vertices"]
    field = _smooth(rng.standard_normal(len(v)), h["faces"], 8)
    field *= (fit_error_mm / 1000.0) * h["units"] / max(field.std(), 1e-12)
    h["body_vertices"] = v + _normals(v, h["faces"]) * field[:, None]


def run(args) -> None:

    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.renders import list_scans, load_scan
    from hcdata.scans import discover_scans
    from hcdata.synth import make_human, write_human

    work = args.work
    seeds = parse_seeds(args.seeds)
    for s in seeds:  # one human per seed, with synth's own seed -> template rule
        h = make_human(s * 1000)
        if args.fit_error > 0:
            perturb_body(h, args.fit_error, s)
        write_human(work / "scans", f"synth_seed{s:03d}", h, textured=(s % 3 == 2))
    t0 = time.perf_counter()
    res = render_all(discover_scans(work / "scans"), work / "renders",
                     RenderOptions(rig=RigConfig(width=args.size, height=args.size)))
    bad = [(r.scan_id, r.reason) for r in res if r.status == "failed"]
    if bad:
        sys.exit(f"render failed: {bad}")
    print(f"rendered {len(seeds)} humans (seeds {args.seeds}, body fit error {args.fit_error} mm RMS) at "
          f"{args.size}² in {time.perf_counter() - t0:.1f} s")

    totals = {"body": np.zeros((NUM_CLASSES + 1,) * 2, np.int64), "garment": np.zeros((NUM_CLASSES + 1,) * 2, np.int64)}
    print(f"{'scan':<18} {'body mIoU':>10} {'garment mIoU':>13} {'body fg':>8} {'garment fg':>11}")
    for d in list_scans(work / "renders"):
        scan = load_scan(d)
        views = [v for v in scan.view_names if args.views == "all" or v.startswith(args.views + "_")]
        per = {k: np.zeros_like(v) for k, v in totals.items()}
        for v in views:
            gt = scan.read(v, "gt_labels")
            alpha = scan.read(v, "alpha") > 0
            per["body"] += confusion(body_prior_labels(alpha, scan.read(v, "parts")), gt)
            per["garment"] += confusion(body_prior_labels(alpha, scan.read(v, "parts"), scan.read(v, "prior")), gt)
        for k in totals:
            totals[k] += per[k]
        tb, tg = iou_table(per["body"]), iou_table(per["garment"])
        print(f"{scan.scan_id:<18} {miou(tb):>10.3f} {miou(tg):>13.3f} {miou(tb, True):>8.3f} {miou(tg, True):>11.3f}")
    tb, tg = iou_table(totals["body"]), iou_table(totals["garment"])
    print(f"{'ALL':<18} {miou(tb):>10.3f} {miou(tg):>13.3f} {miou(tb, True):>8.3f} {miou(tg, True):>11.3f}")
    print("\nper-class IoU (all scans pooled; - = class neither in ground truth nor predicted)")
    print(f"{'class':<16} {'body':>6} {'garment':>8}   gt share")
    gt_share = totals["body"][:NUM_CLASSES].sum(1) / max(totals["body"].sum(), 1)
    for c, name in enumerate(CLASS_NAMES):
        if name in tb or name in tg:
            cell = lambda t, w: f"{t[name]:>{w}.3f}" if name in t else f"{'-':>{w}}"  # noqa: E731
            print(f"{name:<16} {cell(tb, 6)} {cell(tg, 8)}   {gt_share[c]:.3f}")
    for k, cm in totals.items():
        cov = 1.0 - cm[:, NUM_CLASSES].sum() / max(cm.sum(), 1)
        acc = np.trace(cm[:, :NUM_CLASSES]) / max(cm.sum(), 1)
        print(f"{k:>8}: pixel accuracy {acc:.3f}, coverage (not 255) {cov:.3f}")
    print_confusions(totals["garment"], "garment")


def top_confusions(cm: np.ndarray, n: int = 5) -> list[tuple[str, str, int]]:
    """The n largest off-diagonal cells: (true, predicted, pixels); predicted 255 = "undecided"."""
    off = cm.copy()
    np.fill_diagonal(off, 0)
    order = np.argsort(off.ravel(), kind="stable")[::-1][:n]
    name = lambda c: CLASS_NAMES[c] if c < NUM_CLASSES else "undecided"  # noqa: E731
    return [(name(i // off.shape[1]), name(i % off.shape[1]), int(off.ravel()[i])) for i in order if off.ravel()[i] > 0]


def print_confusions(cm: np.ndarray, label: str, n: int = 5) -> None:
    print(f"five largest confusions ({label}): " + "; ".join(f"{t} -> {p} {k}" for t, p, k in top_confusions(cm, n)))


if __name__ == "__main__":
    main()
