"""Label fusion on the synthetic humans: time per scan, consistency and accuracy before / after.

    .venv/bin/python bench/bench_labels.py [--count 6] [--size 128] [--workdir DIR]

Synthesizes ``count`` humans (seed 0), renders them at ``size``², writes the body-prior labels
``hcdata annotate --auto`` writes on its 8 default views, fuses them (``hcdata labels fuse``) and
scores both sets against ground truth derived from synth's own per-vertex parts (one class per
triangle: the majority of its corners), drawn through the face_id pass; then does the same
for a simulated imprecise annotator (see :func:`simulated`). Times are ratios
against reading the scan's 36 face_id maps (the I/O every fusion needs), same process.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hcdata import format as fmt  # noqa: E402
from hcdata.classes import body_prior_labels  # noqa: E402
from hcdata.labels.consistency import cross_view_consistency  # noqa: E402
from hcdata.labels.fuse import fuse_scan  # noqa: E402
from hcdata.labels.labelsets import read_set  # noqa: E402
from hcdata.labels.score import score_sets, set_confusion, scores_from_confusion  # noqa: E402
from hcdata.renders import list_scans, load_scan  # noqa: E402

AUTO_VIEWS = ("full_000", "full_003", "full_006", "full_009", "upper_000", "upper_006", "face_000", "face_006")


def gt_faces(index: int) -> np.ndarray:
    from hcdata.synth.humans import make_human

    h = make_human(index)  # write_samples(seed=0): scan i is make_human(i)
    corner = h["labels"][h["faces"]].astype(np.int64)
    out = corner[:, 0].copy()
    two = corner[:, 1] == corner[:, 2]
    out[two] = corner[two, 1]
    return out.astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_labels_"))
    samples, renders = work / "samples", work / f"renders{args.size}"
    write_samples(samples, args.count, seed=0)
    t = time.perf_counter()
    render_all(discover_scans(samples), renders, RenderOptions(rig=RigConfig(width=args.size, height=args.size)))
    print(f"rendered {args.count} scans at {args.size}² in {time.perf_counter() - t:.1f} s ({work})")

    rows, conf = [], {"labels": 0, "fused@8": 0, "fused@36": 0}
    for d in list_scans(renders):
        scan = load_scan(d)
        for v in AUTO_VIEWS:
            fmt.write_png(fmt.label_path(d, v), body_prior_labels(scan.read(v, "alpha") > 0, scan.read(v, "parts")))
        t = time.perf_counter()
        for v in scan.view_names:
            scan.read(v, "face_id")
        t_io = time.perf_counter() - t
        t = time.perf_counter()
        rec = fuse_scan(d, consistency=False)
        t_fuse = time.perf_counter() - t
        scan = load_scan(d)
        labels, fused = read_set(scan, "labels"), read_set(scan, fmt.FUSED_LABELS_DIR)
        t = time.perf_counter()
        c_after = cross_view_consistency(scan, fused)
        t_cons = time.perf_counter() - t
        c_before = cross_view_consistency(scan, labels)
        table = np.concatenate([[0], gt_faces(int(d.name.split("_")[-1]))]).astype(np.uint8)
        gt = {v: table[scan.read(v, "face_id")] for v in scan.view_names}
        conf["labels"] = conf["labels"] + set_confusion(labels, gt)
        conf["fused@8"] = conf["fused@8"] + set_confusion({v: fused[v] for v in labels}, gt)
        conf["fused@36"] = conf["fused@36"] + set_confusion(fused, gt)
        s_l, s_f = score_sets(labels, gt), score_sets(fused, gt)
        rows.append((d.name, t_io, t_fuse, t_cons, c_before, c_after, s_l["miou"], s_f["miou"],
                     rec["agreement"], rec["unseen_faces_filled"], rec["outliers"]))
    print(f"\n{'scan':<14} {'io s':>6} {'fuse s':>7} {'x io':>6} {'cons s':>7} {'cons before':>11} "
          f"{'after':>7} {'mIoU lab':>8} {'fused':>6} {'agree':>6} {'filled':>6} outliers")
    for r in rows:
        print(f"{r[0]:<14} {r[1]:6.3f} {r[2]:7.3f} {r[2] / r[1]:6.1f} {r[3]:7.3f} {r[4]:11.4f} {r[5]:7.4f} "
              f"{r[6]:8.4f} {r[7]:6.4f} {r[8]:6.4f} {r[9]:6d} {','.join(r[10]) or '-'}")
    print(f"\nmean fuse {np.mean([r[2] for r in rows]):.3f} s/scan (x{np.mean([r[2] / r[1] for r in rows]):.1f} "
          f"the face_id reads), consistency {np.mean([r[3] for r in rows]):.3f} s/scan; "
          f"consistency before {np.mean([r[4] for r in rows]):.4f} -> after {np.mean([r[5] for r in rows]):.4f}")
    print("\nbody-prior labels (annotate --auto) against per-triangle ground truth, all scans (Background included):")
    for name, c in conf.items():
        s = scores_from_confusion(c)
        print(f"  {name:<9} coverage {s['coverage']:.4f}  accuracy {s['accuracy']:.4f}  mIoU {s['miou']:.4f}")
    simulated(renders)


def simulated(renders: Path) -> None:
    """Right classes, imprecise masks: ground truth on the 8 views, each view's map shifted by
    up to 1 px in x and y (a misregistered mask edge), and in one view per scan the upper body
    leaked into one wrong class (a trousers mask that spilled over the shirt)."""
    rng = np.random.default_rng(0)
    conf = {"input@8": 0, "fused@8": 0, "fused@36": 0}
    flagged = 0
    cons = []
    for d in list_scans(renders):
        scan = load_scan(d)
        table = np.concatenate([[0], gt_faces(int(d.name.split("_")[-1]))]).astype(np.uint8)
        gt = {v: table[scan.read(v, "face_id")] for v in scan.view_names}
        leak_view = AUTO_VIEWS[int(rng.integers(len(AUTO_VIEWS)))]
        sim = {}
        for v in AUTO_VIEWS:
            dy, dx = rng.integers(-1, 2, 2)
            m = np.roll(gt[v], (int(dy), int(dx)), axis=(0, 1))
            if v == leak_view:
                leak = m > 0
                leak[int(0.55 * m.shape[0]):] = False
                m[leak] = 12  # Lower_Clothing over the shirt, arms, hands, face
            sim[v] = m
            fmt.write_png(fmt.label_path(d, v), m)
        rec = fuse_scan(d, consistency=False)
        flagged += rec["outliers"] == [leak_view]
        print(f"  {d.name}: leaked {leak_view} (kept {rec['views'][leak_view]['kept']:.3f}, median "
              f"{np.median([x['kept'] for x in rec['views'].values()]):.3f}), outliers {rec['outliers'] or '-'}")
        fused = read_set(load_scan(d), fmt.FUSED_LABELS_DIR)
        cons.append((cross_view_consistency(scan, sim), cross_view_consistency(scan, fused)))
        conf["input@8"] = conf["input@8"] + set_confusion(sim, gt)
        conf["fused@8"] = conf["fused@8"] + set_confusion({v: fused[v] for v in sim}, gt)
        conf["fused@36"] = conf["fused@36"] + set_confusion(fused, gt)
    n = len(cons)
    print(f"\nsimulated annotator (<= 1 px shifts, one leaked view per scan): leaked view flagged as "
          f"the only outlier in {flagged}/{n} scans; consistency {np.mean([c[0] for c in cons]):.4f} -> "
          f"{np.mean([c[1] for c in cons]):.4f}")
    for name, c in conf.items():
        s = scores_from_confusion(c)
        print(f"  {name:<9} coverage {s['coverage']:.4f}  accuracy {s['accuracy']:.4f}  mIoU {s['miou']:.4f}")


if __name__ == "__main__":
    main()
