"""CPU tile rasterizer vs the brute-force dense reference (8k Gaussians, 64^2 and 128^2).

Plain script, one process: prints time (forward and forward+backward), peak memory above the
baseline (Linux VmHWM after malloc_trim, reset through /proc/self/clear_refs) and the max abs difference of all
outputs and gradients. Run: .venv/bin/python bench/bench_raster.py
"""
from __future__ import annotations

import ctypes
import gc
import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hcmodel.cameras import intrinsics, look_at_w2c  # noqa: E402
from hcmodel.render import rasterize  # noqa: E402

KEYS = ("rgb", "alpha", "depth", "normal", "features")
GRAD_NAMES = ("means", "quats", "scales", "opacities", "colors", "features")


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1])
    return -1


def reset_peak():
    """Give freed heap pages back to the OS (glibc malloc_trim), then reset the RSS peak, so
    VmHWM - VmRSS afterwards is the memory the next run really needed."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    return _rss_kib("VmRSS:")


def peak_mib(base_kib: int) -> float:
    return (_rss_kib("VmHWM:") - base_kib) / 1024


def scene(n: int, res: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    # a human-sized box ([-0.3,0.3] x [-0.9,0.9] x [-0.2,0.2]) seen from 2.8 m, 8k Gaussians
    means = (torch.rand(1, n, 3, generator=g) - 0.5) * torch.tensor([0.6, 1.8, 0.4])
    quats = torch.nn.functional.normalize(torch.randn(1, n, 4, generator=g), dim=-1)
    scales = torch.rand(1, n, 3, generator=g) * 0.03 + 0.005
    opac = torch.rand(1, n, generator=g)
    sh = torch.randn(1, n, 16, 3, generator=g) * 0.3
    feats = torch.randn(1, n, 32, generator=g)
    focal = res / (2 * math.tan(math.radians(39.6) / 2))
    K = intrinsics(focal, res, res)[None, None]
    w2c = look_at_w2c((0.0, 0.2, -2.8))[None, None]
    return dict(means=means, quats=quats, scales=scales, opacities=opac, colors=sh,
                features=feats, K=K, w2c=w2c)


def run(sc, res, backend, backward: bool):
    leaf = {k: (v.clone().requires_grad_(backward) if k in GRAD_NAMES else v) for k, v in sc.items()}
    out = rasterize(leaf["means"], leaf["quats"], leaf["scales"], leaf["opacities"], leaf["colors"],
                    leaf["K"], leaf["w2c"], res, res, features=leaf["features"], backend=backend)
    grads = None
    if backward:
        loss = sum((out[k] * (i + 1)).mean() for i, k in enumerate(KEYS))
        loss.backward()
        grads = {k: leaf[k].grad for k in GRAD_NAMES}
    return {k: v.detach() for k, v in out.items()}, grads


def timed(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return min(times), result  # min: robust to other load on a shared machine


def main():
    torch.set_num_threads(max(1, torch.get_num_threads()))
    n = 8000
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, N = {n} Gaussians, 1 view")
    for res in (64, 128):
        sc = scene(n, res)
        run(sc, res, "torch", True)  # warm-up
        rows = {}
        for backend, reps in (("torch", 5), ("dense", 1)):
            for backward in (False, True):
                base = reset_peak()
                t, (out, grads) = timed(lambda: run(sc, res, backend, backward), reps)
                rows[(backend, backward)] = (t, peak_mib(base), out, grads)
        tf, mf, out_t, _ = rows[("torch", False)]
        df, md, out_d, _ = rows[("dense", False)]
        tb, mb, _, g_t = rows[("torch", True)]
        db, mdb, _, g_d = rows[("dense", True)]
        diff = max((out_t[k] - out_d[k]).abs().max().item() for k in KEYS)
        gdiff = max(((g_t[k] - g_d[k]).abs().max() / g_d[k].abs().max().clamp_min(1e-30)).item()
                    for k in GRAD_NAMES)
        print(f"{res}x{res}: forward  tile {tf * 1e3:8.1f} ms  dense {df * 1e3:8.1f} ms  "
              f"speed-up {df / tf:6.1f}x | peak mem tile {mf:7.1f} MiB dense {md:7.1f} MiB")
        print(f"{res}x{res}: fwd+bwd  tile {tb * 1e3:8.1f} ms  dense {db * 1e3:8.1f} ms  "
              f"speed-up {db / tb:6.1f}x | peak mem tile {mb:7.1f} MiB dense {mdb:7.1f} MiB")
        print(f"{res}x{res}: max |tile - dense| over outputs {diff:.2e}; "
              f"max relative gradient diff {gdiff:.2e}; alpha coverage "
              f"{(out_t['alpha'] > 0.5).float().mean().item():.2f}")


if __name__ == "__main__":
    main()
