"""Clicks per scan to a scan mIoU target, through the real session, with the tool's defaults.

    PYTHONPATH=. .venv/bin/python bench/bench_scan_effort.py --renders DIR [--scans 8]
        [--tools defaults,no-prior,points,per-image] [--targets 0.85,0.9] [--cap 60]
        [--budgets 5,10,20] [--workers 2] [--brush] [--no-undo] [--lift-agree X] [--json OUT]

DIR: rendered scans with a ``gt_labels`` pass (``hcdata render`` of scans with ``mesh.labels.npy``,
e.g. ../shared/devdata after ``hcdata fit``; or ``hcdata synth`` humans, which carry it). The
views are the 8 ``hcdata annotate`` labels by default; the engine the installed model
(``hcdata models get mobile-sam``), one onnxruntime thread per worker.

The annotator is annotate/simulate_session.py: each click goes where fixing the error region
would raise the scan's mIoU most, through ``Annotation.click`` (the session the UI serves). Tools:
  defaults   Annotation(prior=True), click() without flags: what `hcdata annotate` does
             (pre-labels under the masks, every click's mask lifted into the other views);
  no-prior   the same with the pre-label layer off (--no-prior);
  points     click(..., lift=False): clicks propagated as points (the older carry);
  per-image  prior off, click(..., propagate=False): a per-image SAM tool, the baseline.
The annotator undoes a click that lowered the scan mIoU (the click counts) and gives a class up
after 2 undone clicks (``--no-undo``: it keeps every click); ``--brush``: a given-up class is
painted with lifted brush strokes, one action each.
NoC@t: actions until the scan mIoU (classes of its ground truth, IoU pooled over the 8 views,
scan pixels) first reached t; ``--cap`` when it never did. mIoU@B: after B actions.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOOLS = {  # name: (Annotation prior, click keyword arguments)
    "defaults": (True, {}),
    "no-prior": (False, {}),
    "points": (True, {"lift": False}),
    "per-image": (False, {"propagate": False}),
}


def run_scan(job) -> dict:
    scan_dir, tools, targets, cap, model, threads, undo, lift_agree, brush = job
    from annotate.engines.factory import installed_engine
    from annotate.state import compose

    if lift_agree is not None:
        compose.LIFT_AGREE = lift_agree
    from annotate.session import Annotation
    from annotate.simulate_session import ScanClick, Truth, confusion, simulate_session
    from hcdata.classes import CLASS_NAMES
    from hcdata.renders import load_scan

    engine = installed_engine(model, threads=threads)
    out = {"scan": Path(scan_dir).name, "tools": {}}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / Path(scan_dir).name  # the session writes nothing into the input
        shutil.copytree(scan_dir, work, ignore=shutil.ignore_patterns("annotation", "labels"))
        scan = load_scan(work)
        cache = Path(tmp) / "cache"
        for tool in tools:
            prior, kw = TOOLS[tool]
            ann = Annotation(work, engine, cache_dir=cache, prior=prior, autosave=False, resume=False)
            if "gt_labels" not in scan.passes:
                raise SystemExit(f"bench: {scan_dir}: no gt_labels pass (render scans with mesh.labels.npy)")
            truth = Truth.from_maps({v: scan.read_stored(v, "gt_labels") for v in ann.views},
                                    {v: ann.pixels(v)["alpha"] for v in ann.views})
            t0 = time.perf_counter()
            for v in ann.views:
                ann.embedding(v)
            enc = time.perf_counter() - t0
            t0 = time.perf_counter()
            run = simulate_session(ann, truth, target=max(targets), cap=cap, click_kwargs=kw, undo=undo,
                                   brush=brush)
            conf = confusion(truth, {v: ann.labels(v) for v in ann.views})
            per_class = {CLASS_NAMES[c]: round(float(conf[c, c] / (conf[c].sum() + conf[:, c].sum() - conf[c, c])), 3)
                         for c in np.flatnonzero(conf.sum(1))}
            out["tools"][tool] = {"class_iou_end": per_class,
                "curve": run.curve, "noc": {t: run.noc(t, cap) for t in targets},
                "clicks": [(c.view, round(c.x, 1), round(c.y, 1), c.positive, c.cls, c.undone)
                           if isinstance(c, ScanClick) else
                           ("stroke", c.view, c.cls, round(c.radius, 2), len(c.points), c.undone)
                           for c in run.clicks], "strokes": run.strokes,
                "click_s": run.seconds_per_click, "encode_s": enc, "seconds": time.perf_counter() - t0}
            print(f"[{out['scan']}] {tool}: " + ", ".join(f"NoC@{round(t * 100)} {run.noc(t, cap)}" for t in targets)
                  + f", mIoU@0 {run.curve[0]:.3f}, end {run.curve[-1]:.3f} after {len(run.clicks)} actions "
                  f"({run.strokes} strokes), "
                  f"{np.median(run.seconds_per_click or [0]) * 1e3:.0f} ms median per click; "
                  f"class IoU at the end {per_class}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=Path, required=True)
    ap.add_argument("--scans", type=int, default=8)
    ap.add_argument("--tools", default="defaults,no-prior,per-image")
    ap.add_argument("--targets", default="0.85,0.9")
    ap.add_argument("--cap", type=int, default=60)
    ap.add_argument("--budgets", default="5,10,20")
    ap.add_argument("--model", default="mobile-sam")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-undo", action="store_true", help="the annotator never undoes a click")
    ap.add_argument("--brush", action="store_true", help="classes given up on clicks are painted "
                    "with the brush (strokes lifted like the UI's); NoC then counts clicks + strokes")
    ap.add_argument("--lift-agree", type=float, default=None, help="a lifted mask keeps SAM's answer "
                    "when it agrees with the projection by this IoU, else the projection (default: "
                    "annotate's LIFT_AGREE; 0: always SAM's answer)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    tools = [t for t in args.tools.split(",") if t]
    if set(tools) - set(TOOLS):
        raise SystemExit(f"bench: tools are {list(TOOLS)}")
    from hcdata.models import installed, models_root
    from hcdata.renders import list_scans

    if installed(args.model) is None:
        raise SystemExit(f"bench: model {args.model!r} is not installed in {models_root()} "
                         f"(`hcdata models get {args.model}`)")
    targets = tuple(float(t) for t in args.targets.split(","))
    budgets = tuple(int(b) for b in args.budgets.split(","))
    dirs = list_scans(args.renders)[: args.scans]
    jobs = [(str(d), tools, targets, args.cap, args.model, args.threads, not args.no_undo, args.lift_agree, args.brush)
            for d in dirs]
    t0 = time.perf_counter()
    if args.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
            scans = pool.map(run_scan, jobs)
    else:
        scans = [run_scan(j) for j in jobs]
    print(f"\n{len(scans)} scans, 8 views each, cap {args.cap} clicks per scan, model {args.model}")
    head = ["tool"] + [f"NoC@{round(t * 100)}" for t in targets] + ["NoC / per-image"] + \
        [f"mIoU@{b}" for b in (0,) + budgets] + ["s per click, 8 views relabelled (median)"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    base = None
    if "per-image" in tools:
        base = np.mean([s["tools"]["per-image"]["noc"][targets[0]] for s in scans])
    for tool in tools:
        runs = [s["tools"][tool] for s in scans]
        noc = [np.mean([r["noc"][t] for r in runs]) for t in targets]
        at = [np.mean([r["curve"][min(b, len(r["curve"]) - 1)] for r in runs]) for b in (0,) + budgets]
        ms = np.median(np.concatenate([r["click_s"] for r in runs if r["click_s"]] or [[0]])) * 1e3
        ratio = f"{noc[0] / base:.2f}" if base else "-"
        print("| " + " | ".join([tool] + [f"{n:.1f}" for n in noc] + [ratio] + [f"{a:.3f}" for a in at]
                                + [f"{ms / 1e3:.2f}"]) + " |")
    for tool in tools:
        print(f"  {tool}: NoC@{round(targets[0] * 100)} per scan "
              + ", ".join(f"{s['scan']} {s['tools'][tool]['noc'][targets[0]]}" for s in scans))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s wall on {platform.node()} ({os.cpu_count()} cores), "
          f"--workers {args.workers}")
    if args.json:
        from hcdata.format import atomic_write_json

        atomic_write_json(args.json, {"scans": scans, "args": {k: str(v) for k, v in vars(args).items()}})


if __name__ == "__main__":
    main()
