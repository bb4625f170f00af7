"""Measure HDF5 compression for shards: size ratio, write and read MB/s, per pass.

    .venv/bin/python bench/bench_compression.py                  # mesh-style fake renders
    .venv/bin/python bench/bench_compression.py --renders DIR    # a real renders folder

Writes every pass of the scans with the shard layout (chunks (1,H,W(,C)), one per view) once per
codec, then reads every chunk back. Files live in a temp dir, so reads come from the page cache:
the numbers are the codec's CPU cost, not the disk's. MB = 1e6 bytes of stored (raw) arrays.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from hcdata.shards.pack import compression_kwargs, load_scan_for_pack  # noqa: E402
from hcdata.renders import list_scans  # noqa: E402

CODECS = ["none", "lzf", "lzf+shuffle", "gzip-1", "gzip-4", "gzip-1+shuffle", "gzip-4+shuffle",
          "blosc-lz4", "blosc-lz4hc-5", "blosc-zstd-3", "blosc2-lz4", "zstd-1", "zstd-3", "zstd-3+shuffle", "zstd-6"]


def load_data(renders: Path | None, n_views: int, size: int) -> tuple[dict[str, list[np.ndarray]], str]:
    if renders is None:
        from _fake_renders import write_scan

        tmp = Path(tempfile.mkdtemp(prefix="bench-renders-"))
        for sid, mesh in (("m0", "human_neutral"), ("m1", "human_woman")):
            write_scan(tmp, sid, size=size, n_views=n_views, n_labelled=0, style="mesh", mesh=mesh)
        renders, what = tmp, f"2 mesh-style fake scans x {n_views} views, {size}²"
    else:
        what = f"renders {renders}"
    data: dict[str, list[np.ndarray]] = {}
    for d in list_scans(renders):
        s = load_scan_for_pack(d)
        for p, a in s.data.items():
            data.setdefault(p, []).append(a)
    return data, what


def bench(data, codec: str, tmpdir: Path, repeats: int = 3) -> dict:
    try:
        kw = compression_kwargs(codec)
    except ValueError as e:
        return {"codec": codec, "error": str(e)}
    raw = sum(a.nbytes for arrs in data.values() for a in arrs)
    best_w, best_r = 1e9, 1e9
    path = tmpdir / f"{codec}.h5"
    for _ in range(repeats):
        t = time.perf_counter()
        with h5py.File(path, "w") as f:
            for p, arrs in data.items():
                for k, a in enumerate(arrs):
                    f.create_dataset(f"{k}/{p}", data=a, chunks=(1,) + a.shape[1:], **kw)
        best_w = min(best_w, time.perf_counter() - t)
        per_pass = {}
        t = time.perf_counter()
        with h5py.File(path, "r") as f:
            for p, arrs in data.items():
                for k, a in enumerate(arrs):
                    ds = f[f"{k}/{p}"]
                    out = np.empty(a.shape[1:], a.dtype)
                    for i in range(a.shape[0]):
                        ds.read_direct(out, np.s_[i])
                    per_pass[p] = per_pass.get(p, 0) + ds.id.get_storage_size()
        best_r = min(best_r, time.perf_counter() - t)
    size = path.stat().st_size
    path.unlink()
    rawp = {p: sum(a.nbytes for a in arrs) for p, arrs in data.items()}
    return {"codec": codec, "ratio": raw / size, "write": raw / best_w / 1e6, "read": raw / best_r / 1e6,
            "per_pass": {p: rawp[p] / max(per_pass[p], 1) for p in data}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=Path, default=None)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--codecs", default=",".join(CODECS))
    args = ap.parse_args()
    data, what = load_data(args.renders, args.views, args.size)
    raw = sum(a.nbytes for arrs in data.values() for a in arrs)
    print(f"data: {what}; {raw / 1e6:.1f} MB stored arrays; passes {list(data)}")
    print(f"h5py {h5py.__version__}, HDF5 {h5py.version.hdf5_version}")
    tmpdir = Path(tempfile.mkdtemp(prefix="bench-comp-"))
    passes = list(data)
    print("| codec | size ratio | write MB/s | read MB/s | " + " | ".join(passes) + " |")
    print("|---|---|---|---|" + "---|" * len(passes))
    for codec in args.codecs.split(","):
        r = bench(data, codec, tmpdir)
        if "error" in r:
            print(f"| {codec} | n/a: {r['error']} |")
            continue
        print(f"| {codec} | {r['ratio']:.2f}x | {r['write']:.0f} | {r['read']:.0f} | "
              + " | ".join(f"{r['per_pass'][p]:.1f}x" for p in passes) + " |", flush=True)


if __name__ == "__main__":
    main()
