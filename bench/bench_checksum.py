"""Cost of the per-chunk fletcher32 checksum in shards: write and read time of the same scans
with the shard layout, zstd-1, with and without the checksum, in one process (ratios).

    .venv/bin/python bench/bench_checksum.py [--views 12] [--size 256] [--repeat 3]

Files live in a temp dir (page cache): the numbers are CPU cost, not the disk's.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import h5py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from hcdata.shards.pack import compression_kwargs, load_scan_for_pack  # noqa: E402


def write_read(path: Path, scans, comp: dict, checksum: bool) -> tuple[float, float, int]:
    t0 = time.perf_counter()
    with h5py.File(path, "w", libver=("v110", "latest"), rdcc_nbytes=0) as f:
        for s in scans:
            g = f.create_group(s.scan_id)
            for p, arr in s.data.items():
                g.create_dataset(p, data=arr, chunks=(1,) + arr.shape[1:], fletcher32=checksum, **comp)
    t1 = time.perf_counter()
    with h5py.File(path, "r") as f:
        for s in scans:
            for p in s.data:
                ds = f[s.scan_id][p]
                for i in range(ds.shape[0]):
                    ds[i]
    return t1 - t0, time.perf_counter() - t1, path.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    from _fake_renders import write_scan
    tmp = Path(tempfile.mkdtemp(prefix="bench-checksum-"))
    for sid, mesh in (("m0", "human_neutral"), ("m1", "human_woman")):
        write_scan(tmp / "r", sid, size=a.size, n_views=a.views, n_labelled=0, style="mesh", mesh=mesh)
    scans = [load_scan_for_pack(tmp / "r" / sid, None) for sid in ("m0", "m1")]
    comp = compression_kwargs("zstd-1")
    best = {}
    for _ in range(a.repeat):  # interleaved, best of n: load on a shared machine only adds
        for checksum in (False, True):
            w, r, size = write_read(tmp / f"c{checksum}.h5", scans, comp, checksum)
            b = best.setdefault(checksum, [w, r, size])
            b[0], b[1] = min(b[0], w), min(b[1], r)
    (w0, r0, s0), (w1, r1, s1) = best[False], best[True]
    print(f"2 mesh-style fake scans x {a.views} views, {a.size}², zstd-1, best of {a.repeat}")
    print(f"write: {w0 * 1e3:.1f} ms -> {w1 * 1e3:.1f} ms with fletcher32 (x{w1 / w0:.3f})")
    print(f"read:  {r0 * 1e3:.1f} ms -> {r1 * 1e3:.1f} ms with fletcher32 (x{r1 / r0:.3f})")
    print(f"size:  {s0} -> {s1} bytes (+{s1 - s0}, x{s1 / s0:.4f})")


if __name__ == "__main__":
    main()
