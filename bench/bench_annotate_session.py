"""A labelling day in two minutes: click and stroke latency and memory over a long session.

    .venv/bin/python bench/bench_annotate_session.py [--clicks 2000] [--strokes 300] [--size 512]

Drives the real server over HTTP (one keep-alive connection, like the page) on a toy scan with
8 views: ``--clicks`` clicks spread over 28 classes × 8 views (every click propagated in 3D,
15 % negative), interleaved with ``--strokes`` brush strokes of ~150 points each. Prints p50/p99
round-trip latency of the first and the last 10 % of clicks and strokes, their ratio (the start
of the same run is the baseline), peak RSS, and the size of prompts.json. Goal (issue 12): p99 at
the end within 2× of the start, RSS under 1 GB. The annotator's own share (round trip minus the
decoder's time, from the Server-Timing header) is printed as well: the tiny decoder's cost grows
with the number of points per object, SAM's nearly does not. The engine is the tests' tiny SAM-shaped ONNX
decoder (exported in a child process, so torch is not in this process' RSS): the bench measures
the annotator, not a model.
"""
from __future__ import annotations

import argparse
import http.client
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import _annot_fixtures as F  # noqa: E402

from annotate.engines import OnnxSamEngine  # noqa: E402
from annotate.web.server import serve_background  # noqa: E402
from annotate.session import Annotation  # noqa: E402

AZIMUTHS = (0, 45, 90, 135, 180, 225, 270, 315)


def export_models(out: Path) -> tuple[Path, Path]:
    code = (f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); import _annot_fixtures as F; "
            f"F.export_tiny_sam({str(out)!r})")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return out / "tiny_encoder.onnx", out / "tiny_decoder.onnx"


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def summary(name: str, xs: list[float]) -> tuple[float, float]:
    k = max(1, len(xs) // 10)
    start, end = xs[:k], xs[-k:]
    s50, s99, e50, e99 = pct(start, 50), pct(start, 99), pct(end, 50), pct(end, 99)
    print(f"{name:8s} n={len(xs):5d}  start p50 {s50:7.1f} ms  p99 {s99:7.1f} ms   "
          f"end p50 {e50:7.1f} ms  p99 {e99:7.1f} ms   end/start p99 {e99 / s99:5.2f}")
    return s99, e99


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clicks", type=int, default=2000)
    ap.add_argument("--strokes", type=int, default=300)
    ap.add_argument("--size", type=int, default=512, help="view side in pixels")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        enc, dec = export_models(tmp / "m")
        scan = F.make_toy_scan(tmp / "renders", size=args.size, azimuths=AZIMUTHS)
        ann = Annotation(scan, OnnxSamEngine(enc, dec, threads=1), views="all")
        srv, _t = serve_background(ann, 0)
        port = srv.server_address[1]
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
        headers = {"Host": f"127.0.0.1:{port}", "Content-Type": "application/json"}

        def post(path: str, body: dict, into: tuple[list, list]) -> None:
            t0 = time.perf_counter()
            conn.request("POST", f"/api/scan/toy{path}", body=json.dumps(body), headers=headers)
            r = conn.getresponse()
            data = r.read()
            dt = time.perf_counter() - t0
            if r.status != 200:
                raise SystemExit(f"{path}: HTTP {r.status}: {data[:200]!r}")
            # Server-Timing: "app;dur=..., decode;dur=..." (ms): the model's share of the reply.
            dec = float(re.search(r"decode;dur=([0-9.]+)", r.getheader("Server-Timing")).group(1)) / 1e3
            into[0].append(dt)
            into[1].append(max(dt - dec, 0.0))

        alpha = {v: np.argwhere(ann.pixels(v)["alpha"]) for v in ann.views}
        ann.encode_all()
        rss_setup = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        combos = [(v, c) for c in range(28) for v in ann.views]  # 28 classes × 8 views
        stroke_every = max(1, args.clicks // max(args.strokes, 1))
        clicks, strokes = ([], []), ([], [])
        t_start = time.perf_counter()
        for i in range(args.clicks):
            view, cls = combos[i % len(combos)]
            y, x = alpha[view][rng.integers(len(alpha[view]))]
            post(f"/view/{view}/click", {
                "x": x + 0.5, "y": y + 0.5, "positive": bool(rng.random() > 0.15), "class": cls}, clicks)
            if i % stroke_every == stroke_every - 1 and len(strokes[0]) < args.strokes:
                y, x = alpha[view][rng.integers(len(alpha[view]))]
                walk = np.cumsum(rng.normal(0, 1.5, (150, 2)), 0) + [x + 0.5, y + 0.5]
                walk = np.clip(walk, 0, args.size - 0.01)
                post(f"/view/{view}/stroke", {
                    "class": int(rng.integers(28)), "radius": float(rng.uniform(2, 8)),
                    "points": walk.round(3).tolist(), "lift": False}, strokes)  # one view (as
                # measured before strokes lifted by default; lifted ones are far slower here)
        wall = time.perf_counter() - t_start
        srv.shutdown()
        srv.server_close()
        ann.close()
        size_mb = (scan / "annotation" / "prompts.json").stat().st_size / 1e6
        n_points = sum(len(ann.state["views"][v]["points"]) for v in ann.views)

    print(f"session: {args.clicks} clicks, {len(strokes[0])} strokes over 28 classes × {len(AZIMUTHS)} "
          f"views at {args.size}², {n_points} points after propagation, {wall:.0f} s")
    print("round trip (HTTP, the page's view of it):")
    c = summary("click", clicks[0])
    s = summary("stroke", strokes[0]) if strokes[0] else (1, 1)
    print("annotator overhead (round trip minus the decoder's time in that request):")
    summary("click", clicks[1])
    if strokes[1]:
        summary("stroke", strokes[1])
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss_mb:.0f} MB (after setup, before the first click: {rss_setup:.0f} MB)   "
          f"prompts.json {size_mb:.2f} MB")
    ok = c[1] <= 2 * c[0] and s[1] <= 2 * s[0] and rss_mb < 1024
    print("goal (p99 end <= 2x start, RSS < 1 GB):", "met" if ok else "NOT met")


if __name__ == "__main__":
    main()
