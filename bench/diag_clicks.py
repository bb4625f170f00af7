"""Where a simulated annotator's clicks go: one line per click through the real session.

    PYTHONPATH=. .venv/bin/python bench/diag_clicks.py SCAN_DIR [--annotator plain|oracle]
        [--tool defaults|per-image|...] [--cap 60] [--brush] [--min-class-px N] [--json OUT]

SCAN_DIR: one rendered scan with a ``gt_labels`` pass (as bench/bench_scan_effort.py takes);
the goal's 8 views (bench_scan_effort.PAPER_VIEWS), the installed MobileSAM, one thread. Per
click: view, class, positive, the size of the wrong region it aimed at, the class shown and
true at the point, pixels changed in the view and in the other views, correct pixels gained
there, the scan mIoU after it and its change, the three classes whose IoU moved most, and the
UI's ``changed`` share (the hint under 1 %). The oracle's undo is applied as the bench does it
(an undone click's row shows what it would have done). Then a summary: clicks that changed
nothing (|Δ| < 0.0002), made the scan worse (Δ < -0.001; "lifted" when most of the loss is in the
other views), repaired the class's previous harmful click, gained under 0.002, or more.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")


def name(c: int) -> str:
    from hcdata.classes import CLASS_NAMES, IGNORE
    return "unlabelled" if c == IGNORE else CLASS_NAMES[c]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", type=Path)
    ap.add_argument("--annotator", default="plain", choices=("plain", "oracle"))
    ap.add_argument("--tool", default="defaults")
    ap.add_argument("--cap", type=int, default=60)
    ap.add_argument("--brush", action="store_true", help="the oracle paints classes it gave up on "
                    "(bench_scan_effort.py --brush); a stroke's row says positive: stroke")
    ap.add_argument("--min-class-px", type=int, default=0, help="classes with fewer ground-truth "
                    "pixels than this over the views are not scored (bench_scan_effort.py's option)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from bench_scan_effort import PAPER_VIEWS, TOOLS

    from annotate.engines.factory import installed_engine
    from annotate.session import Annotation
    from annotate.simulate import Truth, confusion, make_annotator, miou, simulate_session
    from annotate.simulate.scan import ScanStroke
    from hcdata.renders import load_scan

    if args.tool not in TOOLS:
        raise SystemExit(f"diag_clicks: tools are {list(TOOLS)}")
    if not (args.scan / "meta.json").is_file():
        raise SystemExit(f"diag_clicks: {args.scan}: not a rendered scan (no meta.json)")
    prior, kw = TOOLS[args.tool]
    engine = installed_engine("mobile-sam", threads=1)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / args.scan.name
        shutil.copytree(args.scan, work, ignore=shutil.ignore_patterns("annotation", "labels"))
        scan = load_scan(work)
        if "gt_labels" not in scan.passes:
            raise SystemExit(f"diag_clicks: {args.scan}: no gt_labels pass")
        ann = Annotation(work, engine, views=PAPER_VIEWS, cache_dir=Path(tmp) / "cache", prior=prior,
                         autosave=False, resume=False)
        truth = Truth.from_maps({v: scan.read_stored(v, "gt_labels") for v in ann.views},
                                {v: ann.pixels(v)["alpha"] for v in ann.views}, args.min_class_px)
        strat = make_annotator(args.annotator, brush=args.brush)
        maps = {v: ann.labels(v) for v in ann.views}
        conf = confusion(truth, maps)
        present = np.flatnonzero(conf.sum(1))
        cur = miou(conf)

        def ious(cf):
            inter = cf[present, present].astype(float)
            return inter / (cf[present].sum(1) + cf[:, present].sum(0) - inter)

        print(f"{args.scan.name}: classes {[name(c) for c in present]}, mIoU at the start {cur:.3f}")
        start_iou = ious(conf)
        rows = []

        last = [None, None]  # the latest step's maps after it and their confusion

        def step(c, before, after, reply):
            """One row per action, from the label maps before and after it (the session's loop:
            annotate.simulate.simulate_session)."""
            # the maps before are the last step's after unless that step was undone
            conf0 = last[1] if before is last[0] else confusion(truth, before)
            conf2 = confusion(truth, after)
            last[:] = [after, conf2]
            s0, s = miou(conf0), miou(conf2)
            changed = {v: int((before[v] != after[v]).sum()) for v in ann.views}
            gained = {v: int(((after[v] == truth.gt[v]) & truth.valid[v]).sum()
                             - ((before[v] == truth.gt[v]) & truth.valid[v]).sum()) for v in ann.views}
            d_iou = ious(conf2) - ious(conf0)
            stroke = isinstance(c, ScanStroke)
            iy, ix = (int(c.points[0][1]), int(c.points[0][0])) if stroke else (int(c.y), int(c.x))
            row = {"k": len(rows), "view": c.view, "cls": name(c.cls),
                   "positive": "stroke" if stroke else c.positive,
                   "region": int(c.gain) if args.annotator == "plain" else None,
                   "shown": name(int(before[c.view][iy, ix])), "truth": name(int(truth.gt[c.view][iy, ix])),
                   "changed_view": changed[c.view], "changed_other": sum(changed.values()) - changed[c.view],
                   "gained_view": gained[c.view], "gained_other": sum(gained.values()) - gained[c.view],
                   "miou": round(s, 4), "delta": round(s - s0, 4), "undone": bool(strat.undo and s < s0),
                   "share": reply.get("changed", {}).get("share") if isinstance(reply, dict) else None,
                   "moved": {name(int(present[i])): round(float(d_iou[i]), 3)
                             for i in np.argsort(-np.abs(d_iou))[:3]}}
            rows.append(row)
            print(json.dumps(row), flush=True)

        run = simulate_session(ann, truth, target=0.9, cap=args.cap, click_kwargs=kw, undo=strat.undo,
                               annotator=strat, on_step=step)
        for row, secs in zip(rows, run.seconds_per_click):
            row["ms"] = round(secs * 1e3)
        maps = {v: ann.labels(v) for v in ann.views}
        conf, cur = confusion(truth, maps), run.curve[-1]
    cats = {"nothing": 0, "worse": 0, "worse_lifted": 0, "repair": 0, "small": 0, "useful": 0}
    lost = 0.0
    for i, x in enumerate(rows):
        d = x["delta"]
        if abs(d) < 0.0002:
            cats["nothing"] += 1
        elif d < -0.001:
            cats["worse"] += 1
            lost += d
            cats["worse_lifted"] += int(x["gained_other"] < -abs(x["gained_view"]))
        elif i and rows[i - 1]["delta"] < -0.001 and rows[i - 1]["cls"] == x["cls"]:
            cats["repair"] += 1
        elif d < 0.002:
            cats["small"] += 1
        else:
            cats["useful"] += 1
    print(f"{len(rows)} clicks: {cats}; the worse ones lost {-lost:.3f} of scan mIoU; end {cur:.3f}")
    end_iou = ious(conf)
    print("per class, IoU at the start -> at the end (pixels of ground truth):")
    for i in np.argsort(end_iou):
        c = int(present[i])
        print(f"  {name(c):<22} {start_iou[i]:.3f} -> {end_iou[i]:.3f}   ({int(conf[c].sum())} px)")
    if args.json:
        from hcdata.format import atomic_write_json
        atomic_write_json(args.json, {"scan": args.scan.name, "clicks": rows, "summary": cats})


if __name__ == "__main__":
    main()
