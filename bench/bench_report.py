"""`hcdata report` on a large renders folder: cold (no cache) and warm (cached rows and
thumbnails), against the bare cost of reading every meta.json, in one process.

    .venv/bin/python bench/bench_report.py [--scans 2500 --size 512 --workers 2] [--keep DIR]

The dataset is cheap: 3 synth humans are rendered once (all 36 views, --size²); each of the
N scan folders gets its own meta.json (the template's, with its own scan_id) and symlinks to a
template's pass folders and body.npz. A third of them carry 4 labelled views, a third 4
labelled views plus 36 fused views (labels_fused/), a third no labels: the report decodes
every label map it finds, so the mix sets the cost. Goal: 2,500 scans in under a minute on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

from hcdata import format as fmt  # noqa: E402
from hcdata.report.build import build_report  # noqa: E402

LINKED = ("rgb", "alpha", "depth", "normal", "body_normal", "body_depth", "parts", "body.npz")


def make_templates(root: Path, size: int) -> list[Path]:
    from hcdata.render import RenderOptions, render_all
    from hcdata.render.rig import RigConfig
    from hcdata.scans import discover_scans
    from hcdata.synth import write_samples

    write_samples(root / "scans", 3, seed=7)
    out = root / "templates"
    res = render_all(discover_scans(root / "scans"), out, RenderOptions(rig=RigConfig(width=size, height=size)))
    assert all(r.status == "rendered" for r in res), [r.reason for r in res]
    temps = sorted(p for p in out.iterdir() if p.is_dir())
    for t in temps:
        names = [c["name"] for c in fmt.read_meta(t)["cameras"]]
        for v in names[:4]:  # 4 "manual" views: the body-prior part map
            fmt.write_png(t / "labels" / f"{v}.png", fmt.read_png(t / "parts" / f"{v}.png"))
        for v in names:
            fmt.write_png(t / "labels_fused" / f"{v}.png", fmt.read_png(t / "parts" / f"{v}.png"))
    return temps


def make_dataset(temps: list[Path], renders: Path, n: int) -> None:
    metas = [json.loads((t / fmt.META_FILE).read_text()) for t in temps]
    renders.mkdir(parents=True)
    for i in range(n):
        k = i % len(temps)
        sid = f"scan_{i:05d}"
        d = renders / sid
        d.mkdir()
        for name in LINKED:
            os.symlink(temps[k] / name, d / name)
        mode = (i // len(temps)) % 3
        if mode >= 1:
            os.symlink(temps[k] / "labels", d / "labels")
        if mode == 2:
            os.symlink(temps[k] / "labels_fused", d / "labels_fused")
        meta = dict(metas[k], scan_id=sid)  # each its own source mesh, as in a real dataset
        meta["source"] = dict(meta["source"], mesh_sha256=f"{i:064x}")
        (d / fmt.META_FILE).write_text(json.dumps(meta))


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the report's worker pool)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def read_all_meta(renders: Path) -> int:
    n = 0
    for d in sorted(renders.iterdir()):
        n += len(json.loads((d / fmt.META_FILE).read_text())["cameras"])
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=2500)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="Build the data here and keep it.")
    a = ap.parse_args()
    root = a.keep or Path(tempfile.mkdtemp(prefix="bench_report_"))
    try:
        t = time.perf_counter()
        renders = root / "renders"
        if not renders.is_dir():  # --keep DIR of an earlier run: reuse its data
            make_dataset(make_templates(root, a.size), renders, a.scans)
        a.scans = sum(1 for _ in renders.iterdir())
        print(f"dataset: {a.scans} scans ({a.size}², 36 views; 1/3 with 4 labelled views, "
              f"1/3 with 4 + 36 fused, 1/3 none), ready in {time.perf_counter() - t:.1f} s")
        t = time.perf_counter()
        read_all_meta(renders)
        base = time.perf_counter() - t
        print(f"baseline, json.loads of every meta.json: {base:.2f} s")
        out = root / "report"
        shutil.rmtree(out, ignore_errors=True)
        print(f"load average before: {os.getloadavg()[0]:.1f} (this machine is shared: wall times "
              f"stretch with it; CPU time is what 2 idle cores would split)")
        for run in ("cold", "warm"):
            c0 = _cpu()
            res = build_report(renders, out, workers=a.workers)
            cpu = _cpu() - c0
            assert len(res.rows) == a.scans
            print(f"report {run} ({a.workers} workers): {res.seconds:.2f} s wall = {res.seconds / base:.1f}x the "
                  f"baseline, {1000 * res.seconds / a.scans:.2f} ms/scan; CPU {cpu:.1f} s "
                  f"(= {cpu / a.workers:.1f} s on {a.workers} idle cores); page {res.page.stat().st_size / 1e6:.1f} MB; "
                  f"load average {os.getloadavg()[0]:.1f}")
        t = time.perf_counter()
        read_all_meta(renders)
        print(f"baseline again: {time.perf_counter() - t:.2f} s")
    finally:
        if a.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
