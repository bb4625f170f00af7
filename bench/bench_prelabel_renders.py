"""bench_prelabel.py --renders DIR: the zero-click chain on rendered scans with ground truth.

For each scan with a `gt_labels` pass and a body: "stored" = the `prior` pass it was rendered
with; "now" = this tree's garment_prior, recomputed from the scan mesh (meta.json source.mesh)
and the renders' body.npz (timed). Each becomes the per-view label maps `annotate --auto` would
write (hcdata.classes.body_prior_labels), which are fused over all views through the triangles
(hcdata.labels.fuse.fuse_maps, what `hcdata labels fuse` does) and drawn back; the fused maps are
scored against gt_labels (pixels whose ground truth is 255 left out).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench_prelabel import confusion, iou_table, miou, print_confusions

from hcdata.classes import CLASS_NAMES, IGNORE, NUM_CLASSES, body_prior_labels


FAMILIES = {"hair": ("Hair",), "face": ("Face_Neck", "Upper_Lip", "Lower_Lip", "Upper_Teeth", "Lower_Teeth", "Tongue"),
            "upper": ("Upper_Clothing",), "lower": ("Lower_Clothing",), "shoes": ("Left_Shoe", "Right_Shoe"),
            "apparel": ("Apparel",)}


def family_iou(cm: np.ndarray) -> dict[str, float]:
    """IoU of each class family (the issue's goal: hair, face, upper, lower, shoes, apparel),
    classes merged within a family; nan where the family is neither in ground truth nor predicted."""
    out = {}
    for fam, names in FAMILIES.items():
        ids = [CLASS_NAMES.index(n) for n in names]
        tp = cm[np.ix_(ids, ids)].sum()
        union = cm[ids].sum() + cm[:, ids].sum() - tp
        out[fam] = float(tp / union) if union else float("nan")
    return out


def _scan_and_body(scan):
    from hcdata import format as fmt
    from hcdata.body.body import body_from_vertices
    from hcdata.render.run import _scan_surface
    from hcdata.renders import Normalization
    from hcdata.scans import load_scan_mesh

    path = Path(scan.meta["source"]["mesh"])
    if not path.is_absolute() and not path.is_file():  # rendered with a relative path: beside the renders
        path = scan.path.parent.parent / path
    mesh = load_scan_mesh(path)
    surf, _ = _scan_surface(mesh, Normalization.from_json(scan.meta["normalization"]))
    z = np.load(scan.path / fmt.BODY_FILE)
    body = body_from_vertices(z["vertices"].astype(np.float64), z["faces"], str(z["kind"]), parts=z["parts"])
    return surf, body


def recompute_prior(surf, body) -> tuple[np.ndarray, float]:
    """(per-face prior of this tree, seconds) for a rendered scan's surface and body (_scan_and_body)."""
    from hcdata.body.garment import face_albedo, garment_prior

    t0 = time.perf_counter()
    prior = garment_prior(surf.vertices, surf.faces, face_albedo(surf), body, welded_faces=surf.welded_faces)
    return prior, time.perf_counter() - t0


def time_subdivided(scan_id: str, surf, body, levels: int) -> None:
    """Seconds of garment_prior (with and without the colour regions and head rules) on the scan
    and on it subdivided 1..levels times (trimesh: each triangle -> 4, albedo repeated)."""
    import trimesh

    from hcdata.body.garment import GarmentParams, face_albedo, garment_prior
    from hcdata.render.shading import weld

    v, f, alb = surf.vertices, surf.faces, face_albedo(surf)
    plain = GarmentParams(follow_colour=False, head_rules=False)
    for level in range(levels + 1):
        wf = weld(v, f)
        t0 = time.perf_counter()
        garment_prior(v, f, alb, body, welded_faces=wf)
        t1 = time.perf_counter()
        garment_prior(v, f, alb, body, welded_faces=wf, params=plain)
        t2 = time.perf_counter()
        print(f"  {scan_id} x{4 ** level}: {len(f)} triangles, prior + regions {t1 - t0:.1f} s, "
              f"per-triangle prior alone {t2 - t1:.1f} s", flush=True)
        if level < levels:
            v, f = trimesh.remesh.subdivide(v, f)
            alb = np.repeat(alb, 4, axis=0)


def run_renders(args) -> None:
    from hcdata.labels.fuse import fuse_maps
    from hcdata.labels.surface import open_surface, render_labels
    from hcdata.renders import list_scans, load_scan

    want = {s for s in args.scans.split(",") if s}
    K = NUM_CLASSES + 1
    totals = {"stored": np.zeros((K, K), np.int64), "now": np.zeros((K, K), np.int64)}
    rows = []
    for d in list_scans(args.renders):
        scan = load_scan(d)
        if want and scan.scan_id not in want:
            continue
        if "gt_labels" not in scan.passes or "prior" not in scan.passes:
            print(f"{scan.scan_id}: no gt_labels or prior pass, skipped")
            continue
        surf = open_surface(scan)
        views = [v for v in scan.view_names if args.views == "all" or v.startswith(args.views + "_")]
        scan_surf, body = _scan_and_body(scan)  # loaded once: the prior and its timings
        prior_now, secs = recompute_prior(scan_surf, body)
        table = np.concatenate([[0], prior_now]).astype(np.uint8)
        maps = {"stored": {}, "now": {}}
        for v in views:
            alpha = scan.read(v, "alpha") > 0
            maps["stored"][v] = body_prior_labels(alpha, scan.read(v, "parts"), scan.read(v, "prior"))
            maps["now"][v] = np.where(alpha, table[surf.face_ids(v)], 0).astype(np.uint8)
        res = {}
        for k in totals:
            fused, _ = fuse_maps(surf, maps[k])
            cm = np.zeros((K, K), np.int64)
            kept, lab_n = 0, 0
            for v in views:
                pred = render_labels(surf, fused, v)
                cm += confusion(pred, scan.read(v, "gt_labels"))
                sel = (surf.face_ids(v) > 0) & (maps[k][v] != IGNORE)
                kept += int((pred[sel] == maps[k][v][sel]).sum())
                lab_n += int(sel.sum())
            totals[k] += cm
            res[k] = (cm, kept / max(lab_n, 1))
        rows.append((scan.scan_id, res, secs, surf.n_faces))
        if args.subdivide:
            time_subdivided(scan.scan_id, scan_surf, body, args.subdivide)
        print(f"{scan.scan_id:<30} stored {miou(iou_table(res['stored'][0])):.3f}  now "
              f"{miou(iou_table(res['now'][0])):.3f}  (fg {miou(iou_table(res['stored'][0]), True):.3f} -> "
              f"{miou(iou_table(res['now'][0]), True):.3f})  agreement {res['now'][1]:.4f}  "
              f"prior {secs:.1f} s, {surf.n_faces} triangles", flush=True)
        for k in totals:
            print_confusions(res[k][0], f"{scan.scan_id} {k}")
    if not rows:
        raise SystemExit(f"{args.renders}: no rendered scan with gt_labels and a prior pass")
    ts, tn = iou_table(totals["stored"]), iou_table(totals["now"])
    print(f"\nmean of per-scan mIoU: stored {np.mean([miou(iou_table(r[1]['stored'][0])) for r in rows]):.3f}, "
          f"now {np.mean([miou(iou_table(r[1]['now'][0])) for r in rows]):.3f}; pooled: stored {miou(ts):.3f}, "
          f"now {miou(tn):.3f}")
    print(f"{'class':<16} {'stored':>7} {'now':>7}   gt share")
    gt_share = totals["now"][:NUM_CLASSES].sum(1) / max(totals["now"].sum(), 1)
    for c, name in enumerate(CLASS_NAMES):
        if name in ts or name in tn:
            cell = lambda t: f"{t[name]:>7.3f}" if name in t else f"{'-':>7}"  # noqa: E731
            print(f"{name:<16} {cell(ts)} {cell(tn)}   {gt_share[c]:.3f}")
    for k, cm in totals.items():
        print_confusions(cm, f"all scans, {k}")
    print("class families (IoU, pooled over the scans; per scan in brackets):")
    for k, cm in totals.items():
        pooled = family_iou(cm)
        per = [family_iou(r[1][k][0]) for r in rows]
        print(f"  {k:>6}: " + "; ".join(
            f"{fam} {pooled[fam]:.3f} [" + " ".join("-" if np.isnan(p[fam]) else f"{p[fam]:.2f}" for p in per) + "]"
            for fam in FAMILIES))
    print(f"prior runtime per scan: {', '.join(f'{r[0]} {r[2]:.1f} s' for r in rows)}")
