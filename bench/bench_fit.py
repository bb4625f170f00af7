"""`hcdata fit` measured: fitted vs true bodies of synthetic humans, the garment prior with fitted
vs true bodies, seconds per scan; optionally `annotate --auto` mIoU on clothed avatars.

    python bench/bench_fit.py                                  # seeds 1-2 x 4 poses, Anny
    python bench/bench_fit.py --seeds 1-3 --poses a_pose,walking --workers 2
    python bench/bench_fit.py --devdata ../shared/devdata      # + the avatars' --auto mIoU
    python bench/bench_fit.py --no-synthetic --bare --seeds 1  # bare bodies as untextured scans

Synthetic humans (hcdata.synth, posed by hcdata.fit.synth_poses: a_pose, arms_down, walking,
seated) are written twice: with their true body (body.obj) and without it. `hcdata fit` fits the
second set; then both are rendered at --size² (36 views) and scored like bench_prelabel.py.
Geometry, in mm scaled to a 1.75 m person: the symmetric surface distance between fitted and
true body (mean of both directions; 100k area samples, nearest sample), and the aiming joints
(pelvis/chest/neck/head: region centroids of each topology's table, so their definitions differ
a little between Anny and SMPL). With --devdata: each avatar folder (mesh.obj + textures +
face_labels_sapiens28.npy) is copied, fitted, rendered and labelled by `hcdata annotate --auto`;
the written label maps are scored against the rendered ground truth.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

from bench_prelabel import confusion, iou_table, miou, parse_seeds  # noqa: E402

from hcdata.classes import NUM_CLASSES, body_prior_labels  # noqa: E402


def surface_distance(a_v, a_f, b_v, b_f, n=100_000, seed=0) -> float:
    """Symmetric mean surface distance between two meshes (same units as the inputs)."""
    from scipy.spatial import cKDTree

    from hcdata.body.body import _sample_surface

    rng = np.random.default_rng(seed)
    pa, pb = _sample_surface(a_v, a_f, n, rng), _sample_surface(b_v, b_f, n, rng)
    return float((cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean()) / 2)


def score_renders(renders: Path, use_labels: bool = False) -> tuple[dict, np.ndarray]:
    from hcdata import format as fmt
    from hcdata.renders import list_scans, load_scan

    per_scan, total = {}, np.zeros((NUM_CLASSES + 1,) * 2, np.int64)
    for d in list_scans(renders):
        scan = load_scan(d)
        cm = np.zeros_like(total)
        for v in scan.view_names:
            if use_labels and not fmt.label_path(d, v).is_file():
                continue  # annotate writes the views it labels (annotation/record.json)
            gt = scan.read(v, "gt_labels")
            if use_labels:
                pred = fmt.read_png(fmt.label_path(d, v))
            else:
                alpha = scan.read(v, "alpha") > 0
                pred = (body_prior_labels(alpha, scan.read(v, "parts"), scan.read(v, "prior"))
                        if "prior" in scan.passes else np.where(alpha, 255, 0).astype(np.uint8))
            cm += confusion(pred, gt)
        per_scan[d.name] = miou(iou_table(cm))
        total += cm
    return per_scan, total


def render(scans: Path, out: Path, size: int, workers: int) -> None:
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans

    res = render_all(discover_scans(scans), out, RenderOptions(rig=RigConfig(width=size, height=size)),
                     workers=workers)
    bad = [(r.scan_id, r.reason) for r in res if r.status == "failed"]
    if bad:
        sys.exit(f"render failed: {bad}")


def fit(scans: Path, model: str, workers: int):
    from hcdata.fit.run import FitOptions, fit_all
    from hcdata.scans import discover_scans

    t0 = time.perf_counter()
    res = fit_all(discover_scans(scans), FitOptions(model=model), workers=workers, force=True)
    wall = time.perf_counter() - t0
    for r in res:
        print(f"  fit {r.scan_id}: {r.status} {r.reason} {r.seconds:.1f} s "
              f"{r.report.get('scan_to_body_mm_at_1_75m', '')}", flush=True)
    return res, wall


def synthetic(args, work: Path) -> None:
    from hcdata.body import load_body
    from hcdata.fit.synth_poses import pose_human
    from hcdata.synth import make_human, write_human

    poses = args.poses.split(",")
    for s in parse_seeds(args.seeds):
        for p in poses:
            h = pose_human(make_human(s * 1000), p)
            sid = f"s{s:03d}_{p}"
            write_human(work / "true", sid, h, textured=(s % 3 == 2))
            d = write_human(work / "fit", sid, h, textured=(s % 3 == 2))
            (d / "body.obj").unlink()
    res, wall = fit(work / "fit", args.model, args.workers)
    n = len(res)
    print(f"fitted {sum(r.status == 'fitted' for r in res)}/{n} scans in {wall:.1f} s wall "
          f"({wall / n:.1f} s per scan, {args.workers} worker(s), {os.cpu_count()} cores)")
    rows = []
    for r in res:
        if r.status != "fitted":
            continue
        true = load_body(work / "true" / r.scan_id / "body.obj")
        fitb = load_body(work / "fit" / r.scan_id / "body_fit.obj")
        mm = 1750.0 / float(np.ptp(true.vertices[:, 1]))
        sd = surface_distance(true.vertices, true.faces, fitb.vertices, fitb.faces) * mm
        je = np.mean([np.linalg.norm(true.joints[k] - fitb.joints[k]) for k in ("pelvis", "chest", "neck", "head")]) * mm
        rows.append((r.scan_id, sd, je, r.seconds))
    print(f"\n{'scan':<18} {'surface mm':>11} {'joints mm':>10} {'fit s':>7}")
    for sid, sd, je, sec in rows:
        print(f"{sid:<18} {sd:>11.1f} {je:>10.1f} {sec:>7.1f}")
    if rows:
        a = np.array([r[1:] for r in rows])
        print(f"{'MEAN':<18} {a[:, 0].mean():>11.1f} {a[:, 1].mean():>10.1f} {a[:, 2].mean():>7.1f}")
    render(work / "true", work / "r_true", args.size, args.workers)
    render(work / "fit", work / "r_fit", args.size, args.workers)
    pt, tt = score_renders(work / "r_true")
    pf, tf = score_renders(work / "r_fit")
    print(f"\ngarment prior mIoU at {args.size}², 36 views: {'scan':<16} {'true body':>10} {'fitted':>8}")
    for k in pt:
        print(f"{'':<42}{k:<16} {pt[k]:>10.3f} {pf.get(k, float('nan')):>8.3f}")
    print(f"{'':<42}{'ALL (pooled)':<16} {miou(iou_table(tt)):>10.3f} {miou(iou_table(tf)):>8.3f}")


def bare(args, work: Path) -> None:
    """The true bodies themselves as untextured scans (the issue's "bodies given as untextured
    scans"): how close the fitted surface comes when nothing is worn."""
    from hcdata.body import load_body
    from hcdata.fit.synth_poses import pose_human
    from hcdata.synth import make_human
    from hcdata.synth.humans import _obj_text

    poses = args.poses.split(",")
    for s in parse_seeds(args.seeds):
        for p in poses:
            h = pose_human(make_human(s * 1000), p)
            d = work / "bare" / f"s{s:03d}_{p}"
            d.mkdir(parents=True)
            (d / "scan.obj").write_text(_obj_text(h["body_vertices"], h["faces"]))
    res, wall = fit(work / "bare", args.model, args.workers)
    print(f"\nuntextured bare bodies as scans: {'scan':<18} {'surface mm':>11}")
    sds = []
    for r in res:
        if r.status != "fitted":
            print(f"{'':<32}{r.scan_id:<18} {r.status}: {r.reason}")
            continue
        t, f = load_body(work / "bare" / r.scan_id / "scan.obj"), load_body(work / "bare" / r.scan_id / "body_fit.obj")
        mm = 1750.0 / float(np.ptp(t.vertices[:, 1]))
        sds.append(surface_distance(t.vertices, t.faces, f.vertices, f.faces) * mm)
        print(f"{'':<32}{r.scan_id:<18} {sds[-1]:>11.1f}")
    if sds:
        print(f"{'':<32}{'MEAN':<18} {np.mean(sds):>11.1f}   ({wall / len(res):.1f} s per scan)")


def devdata(args, work: Path) -> None:
    dev = work / "dev"
    for d in sorted(Path(args.devdata).iterdir()):
        if not (d / "mesh.obj").is_file():
            continue
        out = dev / d.name
        out.mkdir(parents=True)
        for f in d.iterdir():
            if f.suffix in (".obj", ".mtl", ".png"):
                shutil.copy(f, out / f.name)
        # per-triangle ground truth in the order of the f lines (hcdata/render/gt_labels.py)
        shutil.copy(d / "face_labels_sapiens28.npy", out / "mesh.labels.npy")
    res, wall = fit(dev, args.model, args.workers)
    render(dev, work / "r_dev", args.size, args.workers)
    cmd = [sys.executable, "-m", "hcdata", "annotate", "--renders", str(work / "r_dev"), "--auto"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    print(f"  annotate --auto: rc {p.returncode}: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ''}")
    if p.returncode != 0:
        print(p.stderr[-2000:])
        return
    per, total = score_renders(work / "r_dev", use_labels=True)
    print(f"\ndevdata `annotate --auto` mIoU after `hcdata fit` ({args.size}², 36 views):")
    for r in res:
        print(f"  {r.scan_id:<30} {r.status:<8} fit {r.seconds:5.1f} s  mIoU {per.get(r.scan_id, float('nan')):.3f}  {r.reason}")
    print(f"  {'ALL (pooled)':<30} mIoU {miou(iou_table(total)):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-2")
    ap.add_argument("--poses", default="a_pose,arms_down,walking,seated")
    ap.add_argument("--model", default="anny")
    ap.add_argument("--size", type=int, default=128, help="render size for the mIoU (fit views: 384)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--devdata", type=Path, default=None, help="folder of avatars with ground-truth labels")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--bare", action="store_true", help="also fit the true bodies given as untextured scans")
    ap.add_argument("--work", type=Path, default=None, help="keep everything here (default: temp, removed)")
    args = ap.parse_args()
    ctx = tempfile.TemporaryDirectory(prefix="bench_fit_") if args.work is None else None
    work = Path(ctx.name) if ctx else args.work
    try:
        if not args.no_synthetic:
            synthetic(args, work)
        if args.bare:
            bare(args, work)
        if args.devdata:
            devdata(args, work)
    finally:
        if ctx:
            ctx.cleanup()


if __name__ == "__main__":
    main()
