"""Benchmark of `hcdata render`: ms/view for all passes, against baselines run in this process.

  (a) naive: a new OffscreenRenderer for every view, same passes and outputs;
  (b) the bare GL work alone: the face-id draws + read-back our passes need, nothing else;
  (c) 2 worker processes vs 1 on 4 scans (throughput scaling).

Goals (issue #2): >= 4x faster than (a), <= 1.3x of (b), >= 1.8x scaling.
Usage: python bench/bench_render.py [--size 512] [--views 12] [--faces-x4]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("PYGLET_HEADLESS", "1")


from hcdata import format as fmt  # noqa: E402
from hcdata.render.raster_gl import FaceIdRenderer  # noqa: E402
from hcdata.render.run import RenderOptions, render_all, render_scan, render_views  # noqa: E402
from hcdata.render.rig import RigConfig  # noqa: E402
from hcdata.scans import discover_scans, load_scan_mesh  # noqa: E402
from hcdata.synth import make_human, write_human  # noqa: E402


def make_scans(root: Path, n: int, subdivide: int) -> list:
    import trimesh

    for i in range(n):
        h = make_human(100 + i, template="smpl_male")
        if subdivide:
            v, f = h["scan_vertices"], h["faces"]
            cols = h["colors"]
            for _ in range(subdivide):
                v2, f2 = trimesh.remesh.subdivide(v, f)
                # colours of the new edge midpoints: mean of the edge ends (nearest old vertex is fine)
                from scipy.spatial import cKDTree

                idx = cKDTree(v).query(v2)[1]
                v, f, cols = v2, f2, cols[idx]
            d = root / f"dense{i}"
            d.mkdir(parents=True)
            trimesh.Trimesh(v, f, vertex_colors=cols, process=False).export(d / f"dense{i}.ply")
            (d / "body.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in h["body_vertices"])
                                        + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in h["faces"]))
        else:
            write_human(root, f"s{i}", h, textured=False)
    return discover_scans(root)


def time_ours(src, opts, out) -> float:
    with FaceIdRenderer(opts.rig.width, opts.rig.height) as r:
        render_scan(src, out, opts, r)  # warm-up: context, shader compile
        t, c = time.perf_counter(), time.process_time()
        render_scan(src, out, opts, r)
        n = len(opts.rig.tiers) * opts.rig.tiers[0].n_views
        return (time.perf_counter() - t) / n, (time.process_time() - c) / n


def naive_ms_per_view(src, opts, out, n_views: int) -> float:
    """Same work per view, but the renderer is created and destroyed for each view."""
    from hcdata.body import load_body
    from hcdata.render.run import _scan_surface, body_surface, normalization_for
    from hcdata.render.rig import build_cameras

    sm = load_scan_mesh(src.mesh_path)
    norm = normalization_for(sm.vertices)
    scan, _ = _scan_surface(sm, norm)
    body_n = load_body(src.body_path).transformed(norm.matrix)
    body = body_surface(body_n)
    cams = build_cameras(opts.rig, scan.vertices)[:n_views]
    passes = opts.resolved_passes(True)
    t, c0 = time.perf_counter(), time.process_time()
    face_labels = {}
    if "prior" in passes:  # decided once per scan, as hcdata render does
        from hcdata.body.garment import face_albedo, garment_prior

        face_labels["prior"] = garment_prior(scan.vertices, scan.faces, face_albedo(scan), body_n,
                                             welded_faces=scan.welded_faces)
    for cam in cams:
        with FaceIdRenderer(opts.rig.width, opts.rig.height) as r:
            for c, images in render_views(r, scan, body, [cam], passes, False, face_labels):
                for p, img in images.items():
                    fmt.write_png(fmt.pass_path(out, p, c.name), fmt.encode(p, img))
    return (time.perf_counter() - t) / len(cams), (time.process_time() - c0) / len(cams)


def gl_only_ms_per_view(src, opts) -> float:
    from hcdata.body import load_body
    from hcdata.render.run import _scan_surface, body_surface, normalization_for
    from hcdata.render.rig import build_cameras

    sm = load_scan_mesh(src.mesh_path)
    norm = normalization_for(sm.vertices)
    scan, _ = _scan_surface(sm, norm)
    body = body_surface(load_body(src.body_path).transformed(norm.matrix))
    cams = build_cameras(opts.rig, scan.vertices)
    with FaceIdRenderer(opts.rig.width, opts.rig.height) as r:
        r.set_mesh("scan", scan.vertices, scan.faces, False)
        r.set_mesh("body", body.vertices, body.faces, False)
        r.face_ids("scan", cams[0].K, cams[0].w2c)
        t, c0 = time.perf_counter(), time.process_time()
        for c in cams:
            r.face_ids("scan", c.K, c.w2c)
            r.face_ids("body", c.K, c.w2c)
        return (time.perf_counter() - t) / len(cams), (time.process_time() - c0) / len(cams)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--naive-views", type=int, default=12)
    ap.add_argument("--subdivide", type=int, default=0, help="subdivide the scans (x4 faces each)")
    ap.add_argument("--scans", type=int, default=4, help="scans for the worker-scaling run")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_render_"))
    try:
        srcs = make_scans(tmp / "scans", args.scans, args.subdivide)
        opts = RenderOptions(rig=RigConfig(width=args.size, height=args.size))
        n_faces = len(load_scan_mesh(srcs[0].mesh_path).faces)
        print(f"scan: {n_faces} faces, {args.size}², passes {opts.resolved_passes(True)}")
        (ours, ours_c) = time_ours(srcs[0], opts, tmp / "ours")
        (naive, naive_c) = naive_ms_per_view(srcs[0], opts, tmp / "naive", args.naive_views)
        (gl, gl_c) = gl_only_ms_per_view(srcs[0], opts)
        # wall time, and the process's CPU time (all its threads: GL raster, PNG writers), which
        # a machine shared with other jobs inflates far less
        print(f"hcdata render      {ours * 1e3:8.1f} ms/view, CPU {ours_c * 1e3:6.1f} (all passes, PNG writes included)")
        print(f"(a) naive loop     {naive * 1e3:8.1f} ms/view, CPU {naive_c * 1e3:6.1f}  -> ours is {naive / ours:5.2f}x "
              f"faster, CPU {naive_c / ours_c:5.2f}x (goal >= 4)")
        print(f"(b) bare GL passes {gl * 1e3:8.1f} ms/view, CPU {gl_c * 1e3:6.1f}  -> ours is {ours / gl:5.2f}x of it, "
              f"CPU {ours_c / gl_c:5.2f}x (goal <= 1.3)")
        times = {}
        for w in (1, 2):
            out = tmp / f"w{w}"
            t = time.perf_counter()
            res = render_all(srcs, out, opts, workers=w)
            times[w] = time.perf_counter() - t
            assert all(r.status == "rendered" for r in res), [r.reason for r in res]
        print(f"(c) {len(srcs)} scans: 1 worker {times[1]:.1f} s, 2 workers {times[2]:.1f} s "
              f"-> scaling {times[1] / times[2]:4.2f}x (goal >= 1.8; {os.cpu_count()} cores)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
