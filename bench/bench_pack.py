"""Pack and read throughput against bare baselines, measured in one process, one run.

    .venv/bin/python bench/bench_pack.py [--scans 3 --views 12 --size 512] [--renders DIR]

Pack: the shard writer (arrays already in memory -> finished shard, incl. fsync + sha256) vs the
same bytes written raw (np.tofile; plain h5py, no compression, same chunks), and the whole
`pack()` (PNG decode + hashing + write) end to end. Read: random (scan, view) reads of all
passes through ShardSet vs bare h5py indexing of the same chunks, 1 process and 2 workers.
Goals: pack writer >= 0.7x raw write, reader >= 0.8x bare h5py.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from hcdata.shards.pack import DEFAULT_COMPRESSION, ShardWriter, load_scan_for_pack, pack  # noqa: E402
from hcdata.renders import list_scans  # noqa: E402
from hcdata.shards import open_shards  # noqa: E402


def best(fn, repeats=3):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def _fsync(path):
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def bench_write(scans, renders: Path, tmp: Path, codec: str) -> dict:
    nbytes = sum(s.nbytes for s in scans)

    def raw_tofile():
        p = tmp / "raw.bin"
        with open(p, "wb") as f:
            for s in scans:
                for a in s.data.values():
                    a.tofile(f)
                if s.labels is not None:
                    s.labels.tofile(f)
        _fsync(p)

    def raw_h5():
        p = tmp / "raw.h5"
        with h5py.File(p, "w") as f:
            for s in scans:
                for k, a in s.data.items():
                    f.create_dataset(f"{s.scan_id}/{k}", data=a, chunks=(1,) + a.shape[1:])
                if s.labels is not None:
                    f.create_dataset(f"{s.scan_id}/labels", data=s.labels, chunks=(1,) + s.labels.shape[1:])
        _fsync(p)

    def writer(c):
        def run():
            w = ShardWriter(tmp, "bench-00000.h5", c)
            for s in scans:
                w.add(s)
            w.finish()  # fsync, rename, sha256 of the file
        return run

    def raw_h5_codec():
        from hcdata.shards.pack import compression_kwargs
        kw = compression_kwargs(codec)
        p = tmp / "rawc.h5"
        with h5py.File(p, "w") as f:
            for s in scans:
                for k, a in s.data.items():
                    f.create_dataset(f"{s.scan_id}/{k}", data=a, chunks=(1,) + a.shape[1:], **kw)
        _fsync(p)

    def pack_pipeline(c, renders):
        # pack() itself (manifest, one shard per scan, shard hashing overlapped with the next
        # write) with PNG loading replaced by the arrays already in memory.
        import hcdata.pack as P

        by_name = {s.scan_id: s for s in scans}

        def run():
            out = tmp / "pp"
            shutil.rmtree(out, ignore_errors=True)
            orig = P.load_scan_for_pack
            P.load_scan_for_pack = lambda d, passes=None, **kw: by_name[Path(d).name]
            try:
                pack(renders, out, target_shard_mb=1e-3, progress=False, compression=c)
            finally:
                P.load_scan_for_pack = orig
        return run

    fns = {"tofile": raw_tofile, "h5py_none": raw_h5, "writer_none": writer("none"),
           "pack_none": pack_pipeline("none", renders), f"h5py_{codec}": raw_h5_codec,
           f"writer_{codec}": writer(codec), f"pack_{codec}": pack_pipeline(codec, renders)}
    return {k: nbytes / v / 1e6 for k, v in interleaved(fns).items()}


def interleaved(fns: dict, rounds: int = 3) -> dict:
    """Best time of each function over rounds, methods interleaved so load bursts hit all."""
    out = {k: float("inf") for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            out[k] = min(out[k], time.perf_counter() - t)
    return out


def _reader_views(args):
    out_dir, picks, mode = args
    ss = open_shards(out_dir)
    t = time.perf_counter()
    for sid, i in picks:
        if mode == "stored":
            ss.read_stored(sid, [i])
        else:
            ss.read(sid, [i])
    return len(picks) / (time.perf_counter() - t)


def _bare_views(args):
    out_dir, picks, index = args
    # The strongest bare loop: files opened once, dataset objects cached, plain ds[i] (h5py's
    # f[name] lookup alone costs ~0.6 ms, more than some chunk reads).
    files, dsets = {}, {}
    t = time.perf_counter()
    for sid, i in picks:
        e = index["scans"][sid]
        for p in e["passes"]:
            ds = dsets.get((sid, p))
            if ds is None:
                f = files.get(e["shard"]) or files.setdefault(e["shard"], h5py.File(Path(out_dir) / e["shard"], "r"))
                ds = dsets[sid, p] = f["scans"][sid][p]
            ds[i]
    return len(picks) / (time.perf_counter() - t)


def bench_read(out_dir: Path, n: int, seed: int = 0) -> dict:
    ss = open_shards(out_dir)
    rng = np.random.default_rng(seed)
    ids = ss.scans()
    pairs = [(ids[k], int(rng.integers(ss.info(ids[k])["n_views"]))) for k in rng.integers(len(ids), size=n)]
    res: dict = {}
    _reader_views((out_dir, pairs[:20], "stored"))  # warm the page cache
    methods = (("bare h5py", _bare_views, ss.index), ("ShardSet.read_stored", _reader_views, "stored"),
               ("ShardSet.read (decoded)", _reader_views, "decoded"))
    with mp.get_context("fork").Pool(2) as pool:
        for _ in range(3):  # rounds, methods interleaved; best per method
            for name, fn, arg in methods:
                n = len(pairs) if "decoded" not in name else len(pairs) // 4
                res[name, 1] = max(res.get((name, 1), 0), fn((out_dir, pairs[:n], arg)))
                halves = [(out_dir, pairs[k:n:2], arg) for k in range(2)]
                # aggregate views/s = sum of the two workers' own rates (both run at once)
                res[name, 2] = max(res.get((name, 2), 0), sum(pool.map(fn, halves, chunksize=1)))
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--renders", type=Path, default=None)
    ap.add_argument("--scans", type=int, default=4)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--reads", type=int, default=300)
    ap.add_argument("--codec", default=DEFAULT_COMPRESSION)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-pack-"))
    try:
        renders = args.renders
        if renders is None:
            from _fake_renders import write_scan

            renders = tmp / "renders"
            meshes = ["human_neutral", "human_woman", "human_man"]
            for k in range(args.scans):
                write_scan(renders, f"b{k:02d}", size=args.size, n_views=args.views, n_labelled=2,
                           style="mesh", mesh=meshes[k % 3])
        scans = [load_scan_for_pack(d) for d in list_scans(renders)]
        nbytes = sum(s.nbytes for s in scans)
        print(f"data: {len(scans)} scans x {scans[0].data['rgb'].shape[0]} views, "
              f"{scans[0].height}x{scans[0].width}, {nbytes / 1e6:.1f} MB stored arrays; codec {args.codec}; "
              f"{os.cpu_count()} CPUs; page-cache temp dir {tmp}")
        w = bench_write(scans, renders, tmp, args.codec)
        c = args.codec
        print("\n## write MB/s (stored bytes / s, best of 3, fsync included)")
        print("   writer_* = one ShardWriter, sha256 after the write; pack_* = pack() with arrays in memory,")
        print("   one shard per scan, manifest, hashing overlapped with the next shard")
        for k, v in w.items():
            print(f"  {k:18s} {v:8.0f}")
        for a, b in (("pack_none", "h5py_none"), ("pack_none", "tofile"), (f"pack_{c}", f"h5py_{c}"),
                     (f"pack_{c}", "tofile"), ("writer_none", "h5py_none"), (f"writer_{c}", f"h5py_{c}")):
            print(f"  {a} / {b}: {w[a] / w[b]:.2f}x")
        del scans

        def decode_only():
            import cv2
            for f in sorted(renders.rglob("*.png")):
                cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        t_dec = interleaved({"d": decode_only}, rounds=2)["d"]
        e2e = {}
        for c in ("none", args.codec):
            out = tmp / f"shards-{c}"
            t = time.perf_counter()
            pack(renders, out, progress=False, compression=c, workers=1)
            e2e[c, 1] = nbytes / (time.perf_counter() - t) / 1e6
            shutil.rmtree(out)
            t = time.perf_counter()
            pack(renders, out, progress=False, compression=c, workers=2)
            e2e[c, 2] = nbytes / (time.perf_counter() - t) / 1e6
        print("\n## pack() end to end (PNG decode + sha256 + write), MB/s of stored arrays")
        print(f"  baseline: cv2.imread of every PNG alone: {nbytes / t_dec / 1e6:.0f}")
        for (c, nw), v in e2e.items():
            print(f"  {c:8s} workers={nw}  {v:7.0f}   ({v / w['tofile']:.2f}x np.tofile, "
                  f"{v * t_dec * 1e6 / nbytes:.2f}x PNG decode alone)")
        out = tmp / f"shards-{args.codec}"
        size = sum(p.stat().st_size for p in out.glob("*.h5"))
        print(f"  shard bytes with {args.codec}: {size / 1e6:.1f} MB ({nbytes / size:.2f}x smaller)")
        r = bench_read(out, args.reads)
        print(f"\n## random single-view reads (all passes of one view), views/s, {args.reads} reads")
        for (name, nproc), v in r.items():
            print(f"  {name:24s} procs={nproc}  {v:8.0f}")
        for nproc in (1, 2):
            print(f"  ShardSet.read_stored / bare h5py, procs={nproc}: {r['ShardSet.read_stored', nproc] / r['bare h5py', nproc]:.2f}x"
                  f"   decoded / bare: {r['ShardSet.read (decoded)', nproc] / r['bare h5py', nproc]:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
