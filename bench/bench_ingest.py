"""Benchmark of `hcdata ingest`: entries per minute (all cameras, 3 tiers), against a baseline
run in this process on the same photos: plain read + crop/resize + PNG write of rgb and mask for
the same number of views (what any ingest must at least do), with the same worker count.

Default input: a synthetic MVHumanNet-like capture (48 cameras, JPEG photos 1224×1024, i.e. the
release's half-size images of the 2448×2048 sensors) with --frames entries. --real DIR ingests
a real MVHumanNet outfit folder instead (nothing is downloaded; pass your copy).
Goal (issue 20): >= 10 entries/min on 2 cores at 512².

--stages: instead, one process times each step of the body passes per view (CPU time, no writer
threads) on the first entry: the GL id draw, intersection, normals, part labels, images,
encodings and each pass's PNG write.

Usage: python bench/bench_ingest.py [--size 512] [--cameras 48] [--frames 4] [--workers 2] [--real DIR]
                                    [--stages]
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from hcdata import format as fmt  # noqa: E402
from hcdata.ingest import IngestOptions, discover, ingest_all  # noqa: E402


def baseline_entry(args) -> int:
    """Read every photo + mask of one frame, cut 3 square crops each, resize, write PNGs."""
    frame, out, size = args
    n = 0
    for cam, photo in sorted(frame.photos.items()):
        img = cv2.imread(str(photo), cv2.IMREAD_COLOR)
        mask = cv2.imread(str(frame.masks[cam]), cv2.IMREAD_GRAYSCALE)
        h, w = mask.shape
        for k, side in enumerate((min(h, w), min(h, w) // 3, min(h, w) // 8)):
            y0, x0 = (h - side) // 2, (w - side) // 2
            rgb = cv2.resize(img[y0:y0 + side, x0:x0 + side], (size, size), interpolation=cv2.INTER_AREA)
            a = cv2.resize(mask[y0:y0 + side, x0:x0 + side], (size, size), interpolation=cv2.INTER_AREA)
            fmt.write_png(out / frame.scan_id / f"rgb_{cam}_{k}.png", rgb[..., ::-1])
            fmt.write_png(out / frame.scan_id / f"alpha_{cam}_{k}.png", np.where(a > 127, 255, 0).astype(np.uint8))
            n += 1
    return n


def stage_times(frame, out: Path, size: int) -> None:
    """CPU ms per view of each step of one entry's passes, one process, no writer threads."""
    from hcdata.ingest import entry as E
    from hcdata.render import shading
    from hcdata.render.raster_gl import FaceIdRenderer
    from hcdata.render.run import body_surface, normalization_for

    opts = IngestOptions(size=size)
    body = E.load_entry_body(frame, opts)
    norm = normalization_for(body.vertices)
    body = body.transformed(norm.matrix)
    plan = E.plan_views(frame, E.load_cameras(frame), norm.center, norm.scale, body.joints,
                        E.subject_height(body), opts)
    surf = body_surface(body)
    cpu: dict[str, float] = {}
    pixels = 0
    with FaceIdRenderer(size, size) as r:
        r.set_mesh("body", surf.vertices, surf.faces, double_sided=False)
        for v in plan.views:
            cam = v.camera
            t = time.process_time()

            def lap(name):
                nonlocal t
                now = time.process_time()
                cpu[name] = cpu.get(name, 0.0) + now - t
                t = now

            ids = r.face_ids("body", cam.K, cam.w2c)
            lap("GL id draw + read-back")
            hits = shading.intersect(surf, ids, cam.K, cam.w2c)
            lap("ray/triangle intersection")
            n = shading.normals(surf, hits)
            lap("interpolated normals")
            parts = shading.labels(surf, hits)
            lap("part labels")
            images = {"rgb": v.rgb, "alpha": v.alpha, "body_depth": shading.scatter(hits, hits.depth.astype(np.float32), 0.0),
                      "body_normal": shading.scatter(hits, n.astype(np.float32), 0.0),
                      "parts": shading.scatter(hits, parts, 255, np.uint8)}
            lap("images (scatter)")
            stored = {p: fmt.encode(p, img) for p, img in images.items()}
            lap("encodings (format.encode)")
            for p, img in stored.items():
                fmt.write_png(out / f"{p}.png", img)
                lap(f"PNG {p}")
            pixels += int(hits.mask.sum())
    nv = len(plan.views)
    print(f"stages: {nv} views of {frame.scan_id}, {pixels / nv:.0f} body pixels/view, {len(surf.faces)} faces, {size}²")
    for name, s in cpu.items():
        print(f"  {name:28s} {1000 * s / nv:6.1f} ms/view CPU")
    print(f"  {'total':28s} {1000 * sum(cpu.values()) / nv:6.1f} ms/view CPU")


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--cameras", type=int, default=48)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--photo", default="1224x1024")
    ap.add_argument("--real", type=Path, default=None, help="a real MVHumanNet outfit folder (or a folder of them)")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--stages", action="store_true", help="per-step CPU times of one entry instead")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    try:
        if a.real is None:
            from hcdata.ingest.synthetic import write_capture

            W, H = (int(x) for x in a.photo.split("x"))
            t = time.perf_counter()
            write_capture(tmp / "mvh" / "100001", "mvhumannet", n_cameras=a.cameras, photo_size=(W, H),
                          seed=0, n_frames=a.frames, jpg=True)
            print(f"synthetic capture: {a.cameras} cameras × {a.frames} frames, {W}×{H} JPEG "
                  f"({time.perf_counter() - t:.1f} s to make)")
            src = tmp / "mvh"
        else:
            src = a.real
        frames = discover(src, "mvhumannet")[: a.frames]
        if a.stages:
            (tmp / "stages").mkdir()
            return stage_times(frames[0], tmp / "stages", a.size)
        print(f"{len(frames)} entries, {sum(len(f.photos) for f in frames)} photos, size {a.size}², "
              f"{a.workers} workers, {os.cpu_count()} CPUs")

        out_b = tmp / "baseline"
        c0, t = _child_cpu(), time.perf_counter()
        with ProcessPoolExecutor(a.workers) as ex:
            n_base = sum(ex.map(baseline_entry, [(f, out_b, a.size) for f in frames]))
        t_base, cpu_base = time.perf_counter() - t, _child_cpu() - c0

        out = tmp / "renders"
        c0, t = _child_cpu(), time.perf_counter()
        res = ingest_all(frames, out, IngestOptions(size=a.size), workers=a.workers)
        t_ing, cpu_ing = time.perf_counter() - t, _child_cpu() - c0
        bad = [(r.scan_id, r.reason) for r in res if r.status != "rendered"]
        if bad:
            raise SystemExit(f"ingest failed: {bad}")
        views = sum(r.n_views for r in res)
        print(f"baseline (read + crop/resize + write rgb, alpha): {n_base} views in {t_base:.1f} s "
              f"= {60 * len(frames) / t_base:.1f} entries/min")
        print(f"hcdata ingest (rgb, alpha, body_normal, body_depth, parts; meta): {views} views in {t_ing:.1f} s "
              f"= {60 * len(frames) / t_ing:.1f} entries/min, {1000 * t_ing * a.workers / max(1, views):.0f} "
              f"ms/view/worker")
        print(f"ratio ingest / baseline time: {t_ing / t_base:.2f}x  (goal: >= 10 entries/min)")
        # CPU seconds of the worker processes: what the run costs whatever else the machine runs
        print(f"CPU: baseline {cpu_base:.1f} s, ingest {cpu_ing:.1f} s ({cpu_ing / cpu_base:.2f}x); on "
              f"{a.workers} otherwise idle cores that is {60 * len(frames) * a.workers / cpu_ing:.1f} entries/min "
              f"(baseline {60 * len(frames) * a.workers / cpu_base:.1f})")
    finally:
        if a.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
