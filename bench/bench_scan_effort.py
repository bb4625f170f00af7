"""Clicks per scan to a scan mIoU target, through the real session: the one effort benchmark.

    PYTHONPATH=. .venv/bin/python bench/bench_scan_effort.py [--renders DIR] [--scans 8]
        [--annotator plain,oracle,ritm] [--tools defaults,no-prior,points,per-image,fusion]
        [--views paper|default|LIST] [--targets 0.85,0.9] [--cap 60] [--budgets 5,10,20]
        [--workers 2] [--brush] [--no-undo] [--lift-agree X] [--model mobile-sam|classical]
        [--min-class-px N]
        [--synth N --seed 11 --size 128 --work DIR] [--json OUT]

DIR: rendered scans with a ``gt_labels`` pass (``hcdata render`` of scans with ``mesh.labels.npy``,
e.g. ../shared/devdata after ``hcdata fit``; or ``hcdata synth`` humans, which carry it).
Without --renders, ``--synth N`` synthetic humans (default 2, seed 11; the tests use 0, 4, 7)
are generated and rendered at ``--size`` (default 128) with their true bodies. Views
(``--views``): ``paper`` (default) full_000/003/006/009, upper_000/006, face_000/006 (the
effort goal's 8 views, all three tiers); ``default`` the 8 that ``hcdata annotate`` labels
(full-body tier, every 45°); or a comma list. Engine: the installed model (``hcdata models get
mobile-sam``), one onnxruntime thread per worker; ``--model classical``: annotate's GrabCut.

Annotators (annotate/simulate/, one strategy each, ``--annotator`` takes a list):
  plain   each click at the interior-most pixel of the largest 4-connected wrong region over
          the views; positive for the true class, negative where the wrong class was already
          clicked in that view; no undo, no brush;
  oracle  the gain oracle: each click where fixing the error region raises the scan mIoU most;
          a click that lowered it is undone (it counts) and a class given up after 2 undone
          clicks (``--no-undo``: every click kept); ``--brush``: a given-up class is painted
          with lifted brush strokes, one action each;
  ritm    the per-object protocol (RITM / SimpleClick): view after view, every class largest
          first, clicked at its largest 8-connected error region until IoU 0.90 in that view
          or 20 clicks.
Tools:
  defaults   Annotation(prior=True), click() without flags: what `hcdata annotate` does
             (pre-labels as the classes' starting masks, every click's mask lifted into the
             other views);
  no-prior   the same with the pre-label layer off (--no-prior);
  points     click(..., lift=False): clicks propagated as points (the older carry);
  per-image  prior off, click(..., propagate=False): a per-image SAM tool, the baseline;
  fusion     defaults, and (ritm) a finished view is marked done: its labels fill the others'.
NoC@t: actions until the scan mIoU (classes of its ground truth, IoU pooled over the views,
scan pixels) first reached t; ``--cap`` when it never did. mIoU@B: after B actions.
``--min-class-px N``: classes with fewer ground-truth pixels than N over the views are not
scored (default 0: all are; the issue's metric).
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
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

TOOLS = {  # name: (Annotation prior, click keyword arguments)
    "defaults": (True, {}),
    "no-prior": (False, {}),
    "points": (True, {"lift": False}),
    "per-image": (False, {"propagate": False}),
    "fusion": (True, {}),
}
PAPER_VIEWS = ["full_000", "full_003", "full_006", "full_009", "upper_000", "upper_006",
               "face_000", "face_006"]


def run_scan(job) -> dict:
    (scan_dir, tools, targets, cap, model, threads, undo, lift_agree, brush, annotators, views, clicks,
     min_px) = job
    from annotate.engines.factory import installed_engine
    from annotate.state import compose, edits
    from annotate.views import propagation

    edits.PROMISES = clicks != "before"  # also the reach, the spill cut and the growing choice
    if clicks == "before":
        propagation.LIFT_FINER = None  # every view got the lifted mask
    edits.SEED_WITH_PRELABEL = clicks == "seeded"

    if lift_agree is not None:
        compose.LIFT_AGREE = lift_agree
    from annotate.session import Annotation
    from annotate.simulate import ScanClick, Truth, confusion, make_annotator, simulate_session
    from hcdata.classes import CLASS_NAMES
    from hcdata.renders import load_scan

    if model == "classical":
        from annotate.engines import ClassicalEngine
        engine = ClassicalEngine()
    else:
        engine = installed_engine(model, threads=threads)
    out = {"scan": Path(scan_dir).name, "tools": {}}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / Path(scan_dir).name  # the session writes nothing into the input
        shutil.copytree(scan_dir, work, ignore=shutil.ignore_patterns("annotation", "labels"))
        scan = load_scan(work)
        cache = Path(tmp) / "cache"
        vs = None if views == "default" else views
        missing = [v for v in vs or () if v not in scan.view_names]
        if missing:
            raise SystemExit(f"bench: {scan_dir}: no views {missing} (--views default?)")
        if "gt_labels" not in scan.passes:
            raise SystemExit(f"bench: {scan_dir}: no gt_labels pass (render scans with mesh.labels.npy)")
        truth = None  # the same views and silhouettes for every annotator and tool: read once
        for annotator, tool in [(a, t) for a in annotators for t in tools]:
            prior, kw = TOOLS[tool]
            ann = Annotation(work, engine, views=vs, cache_dir=cache, prior=prior, autosave=False,
                             resume=False)
            if truth is None:
                truth = Truth.from_maps({v: scan.read_stored(v, "gt_labels") for v in ann.views},
                                        {v: ann.pixels(v)["alpha"] for v in ann.views}, min_px)
            t0 = time.perf_counter()
            for v in ann.views:
                ann.embedding(v)
            enc = time.perf_counter() - t0
            t0 = time.perf_counter()
            strat = make_annotator(annotator, undo=undo, brush=brush,
                                   **({"fuse": tool == "fusion"} if annotator == "ritm" else {}))
            run = simulate_session(ann, truth, target=max(targets), cap=cap, click_kwargs=kw,
                                   annotator=strat)
            tool = f"{annotator}/{tool}"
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


def prepare_synth(work: Path, n: int, seed: int, size: int) -> Path:
    """``n`` synthetic humans (hcdata synth) rendered at ``size``² with their true bodies under
    ``work`` (reused when already there); returns the renders folder."""
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples

    samples, renders = work / "samples", work / "renders"
    if not samples.is_dir() or len(list(samples.iterdir())) < n:
        write_samples(samples, n, seed=seed)
    ids = sorted(p.name for p in samples.iterdir() if p.is_dir())[:n]
    res = render_all([s for s in discover_scans(samples) if s.scan_id in ids], renders,
                     RenderOptions(rig=RigConfig(width=size, height=size)))
    bad = [(r.scan_id, r.reason) for r in res if r.status == "failed"]
    if bad:
        raise SystemExit(f"bench: render failed: {bad}")
    return renders


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=Path, help="rendered scans with gt_labels (default: --synth)")
    ap.add_argument("--synth", type=int, default=2, help="synthetic humans when no --renders")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--size", type=int, default=128, help="render size of the synthetic humans")
    ap.add_argument("--work", type=Path, help="keep the synthetic humans and renders here")
    ap.add_argument("--annotator", default="oracle", help="plain, oracle, ritm (a comma list)")
    ap.add_argument("--views", default="paper", help="paper (the goal's 8 views), default "
                    "(annotate's), or a comma list")
    ap.add_argument("--scans", type=int, default=8)
    ap.add_argument("--tools", default="defaults,per-image")
    ap.add_argument("--targets", default="0.85,0.9")
    ap.add_argument("--cap", type=int, default=60)
    ap.add_argument("--budgets", default="5,10,20")
    ap.add_argument("--model", default=None, help="installed model (default mobile-sam; "
                    "classical when none is installed) or classical")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-undo", action="store_true", help="the annotator never undoes a click")
    ap.add_argument("--brush", action="store_true", help="classes given up on clicks are painted "
                    "with the brush (strokes lifted like the UI's); NoC then counts clicks + strokes")
    ap.add_argument("--lift-agree", type=float, default=None, help="a lifted mask keeps SAM's answer "
                    "when it agrees with the projection by this IoU, else the projection (default: "
                    "annotate's LIFT_AGREE; 0: always SAM's answer)")
    ap.add_argument("--clicks", default="now", choices=("now", "seeded", "before"),
                    help="what a click does: now (annotate's default), seeded (a class's first "
                    "click prompts SAM with its pre-label region, edits.SEED_WITH_PRELABEL), "
                    "before (issue 26's tool: a click edits only SAM's mask, no reach, no spill cut, no growing "
                    "choice, every view gets the lifted mask, a later object wins an overlap)")
    ap.add_argument("--min-class-px", type=int, default=0, help="classes with fewer ground-truth "
                    "pixels than this over the views are not scored (default 0: all are)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    tools = [t for t in args.tools.split(",") if t]
    if set(tools) - set(TOOLS):
        raise SystemExit(f"bench: tools are {list(TOOLS)}")
    annotators = [a for a in args.annotator.split(",") if a]
    if set(annotators) - {"plain", "oracle", "ritm"}:
        raise SystemExit("bench: annotators are plain, oracle, ritm")
    views = (PAPER_VIEWS if args.views == "paper" else "default" if args.views == "default"
             else [v for v in args.views.split(",") if v])
    from hcdata.models import installed, models_root
    from hcdata.renders import list_scans

    if args.model is None:
        args.model = "mobile-sam" if installed("mobile-sam") is not None else "classical"
        if args.model == "classical":
            print("bench: no model installed (`hcdata models get mobile-sam`): classical engine")
    if args.model != "classical" and installed(args.model) is None:
        raise SystemExit(f"bench: model {args.model!r} is not installed in {models_root()} "
                         f"(`hcdata models get {args.model}`, or --model classical)")
    tmp = None
    if args.renders is None:
        work = args.work or Path(tempfile.mkdtemp(prefix="scan_effort_"))
        tmp = None if args.work else work
        args.renders = prepare_synth(work, args.synth, args.seed, args.size)
    targets = tuple(float(t) for t in args.targets.split(","))
    budgets = tuple(int(b) for b in args.budgets.split(","))
    dirs = list_scans(args.renders)[: args.scans]
    jobs = [(str(d), tools, targets, args.cap, args.model, args.threads, not args.no_undo,
             args.lift_agree, args.brush, annotators, views, args.clicks, args.min_class_px)
            for d in dirs]
    t0 = time.perf_counter()
    if args.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
            scans = pool.map(run_scan, jobs)
    else:
        scans = [run_scan(j) for j in jobs]
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    tools = [f"{a}/{t}" for a in annotators for t in tools]
    print(f"\n{len(scans)} scans, views {args.views}, cap {args.cap} clicks per scan, model {args.model}, "
          f"clicks {args.clicks}" + (f", classes under {args.min_class_px} px not scored"
                                     if args.min_class_px else ""))
    head = ["tool"] + [f"NoC@{round(t * 100)}" for t in targets] + ["NoC / per-image"] + \
        [f"mIoU@{b}" for b in (0,) + budgets] + ["s per click, 8 views relabelled (median)"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for tool in tools:
        runs = [s["tools"][tool] for s in scans]
        pi = tool.split("/")[0] + "/per-image"
        base = np.mean([s["tools"][pi]["noc"][targets[0]] for s in scans]) if pi in tools else None
        noc = [np.mean([r["noc"][t] for r in runs]) for t in targets]
        at = [np.mean([r["curve"][min(b, len(r["curve"]) - 1)] for r in runs]) for b in (0,) + budgets]
        ms = np.median(np.concatenate([r["click_s"] for r in runs if r["click_s"]] or [[0]])) * 1e3
        ratio = f"{noc[0] / base:.2f}" if base else "-"
        print("| " + " | ".join([tool] + [f"{n:.1f}" for n in noc] + [ratio] + [f"{a:.3f}" for a in at]
                                + [f"{ms / 1e3:.2f}"]) + " |")
    for tool in tools:
        b = budgets[-1]
        print(f"  {tool}: NoC@{round(targets[0] * 100)} / mIoU@{b} per scan "
              + ", ".join(f"{s['scan']} {s['tools'][tool]['noc'][targets[0]]} / "
                          f"{s['tools'][tool]['curve'][min(b, len(s['tools'][tool]['curve']) - 1)]:.3f}"
                          for s in scans))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s wall on {platform.node()} ({os.cpu_count()} cores), "
          f"--workers {args.workers}")
    if args.json:
        from hcdata.format import atomic_write_json

        atomic_write_json(args.json, {"scans": scans, "args": {k: str(v) for k, v in vars(args).items()}})


if __name__ == "__main__":
    main()
