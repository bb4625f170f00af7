"""GPU check (run on a CUDA machine with gsplat installed): timings + gsplat/torch parity.

  python bench/gpu_check.py [--dino PATH]      (without --dino / HC_DINO_WEIGHTS: random DINO)

1. default network forward (bf16 autocast) at 2 views x 512^2, and which SDPA kernels accept
   its attention (pixel-align value dim != key dim and an additive bias);
2. gsplat backend vs the torch backend on the GPU: time and max/mean abs difference of every
   output for a random 20k-Gaussian scene rendered into 4 views at 256^2;
3. rendering the network's own Gaussians (2 x 512^2 pixels) into 4 views at 512^2 with gsplat.
Prints facts only; exits non-zero if parity fails.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hcmodel.cameras import intrinsics, look_at_w2c  # noqa: E402
from hcmodel.config import load_config  # noqa: E402
from hcmodel.network import HumanCrafter, count_parameters  # noqa: E402
from hcmodel.render import gsplat_available, rasterize  # noqa: E402

KEYS = ("rgb", "alpha", "depth", "normal", "features")


def cams(V, res, device, offset=0.0):
    focal = res / (2 * math.tan(math.radians(39.6) / 2))
    K = intrinsics(focal, res, res).expand(1, V, 3, 3).to(device)
    w2c = torch.stack([look_at_w2c((2.8 * math.sin(2 * math.pi * v / V + offset), 0.0,
                                    -2.8 * math.cos(2 * math.pi * v / V + offset)))
                       for v in range(V)])[None].to(device)
    return K, w2c


def cuda_time(fn, repeats=5):
    fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        t = time.perf_counter()
        out = fn()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dino", default=os.environ.get("HC_DINO_WEIGHTS"))
    args = ap.parse_args()
    if not torch.cuda.is_available():
        sys.exit("gpu_check: no CUDA device")
    dev = torch.device("cuda")
    print(f"device {torch.cuda.get_device_name()}, torch {torch.__version__}, "
          f"gsplat available: {gsplat_available()}")

    overrides = [f"model.dino_weights={args.dino}"] if args.dino else ["model.dino_random_init=true"]
    model = HumanCrafter(load_config(None, overrides)).to(dev).eval()
    n = count_parameters(model)
    print(f"params: trainable {n['trainable'] / 1e6:.2f}M, frozen DINO {n['frozen'] / 1e6:.2f}M")
    res, V = 512, 2
    K, w2c = cams(V, res, dev)
    x = torch.rand(1, V, 3, res, res, device=dev)
    prior = torch.randn(1, V, 3, res, res, device=dev)

    from torch.nn.attention import SDPBackend, sdpa_kernel
    for backend in (SDPBackend.EFFICIENT_ATTENTION, SDPBackend.FLASH_ATTENTION, SDPBackend.MATH):
        try:
            with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16), sdpa_kernel([backend]):
                t, out = cuda_time(lambda: model(x, K, w2c, prior), repeats=3)
            print(f"network forward 2 x {res}^2, bf16, SDPA {backend.name}: {t * 1e3:.1f} ms, "
                  f"peak mem {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB")
        except RuntimeError as e:
            print(f"network forward with SDPA {backend.name} only: not supported ({str(e)[:120]})")
        torch.cuda.reset_peak_memory_stats()

    if not gsplat_available():
        sys.exit("gpu_check: gsplat not importable; parity not checked")
    g = torch.Generator(device="cpu").manual_seed(0)
    N, R, Vr = 20000, 256, 4
    sc = dict(means=(torch.rand(1, N, 3, generator=g) - 0.5) * torch.tensor([0.6, 1.8, 0.4]),
              quats=torch.nn.functional.normalize(torch.randn(1, N, 4, generator=g), dim=-1),
              scales=torch.rand(1, N, 3, generator=g) * 0.02 + 0.002,
              opacities=torch.rand(1, N, generator=g),
              colors=torch.randn(1, N, 16, 3, generator=g) * 0.3,
              features=torch.randn(1, N, 32, generator=g))
    sc = {k: v.to(dev) for k, v in sc.items()}
    Kr, w2cr = cams(Vr, R, dev, offset=0.3)
    outs, ok = {}, True
    for backend in ("torch", "gsplat"):
        t, outs[backend] = cuda_time(lambda: rasterize(**sc, K=Kr, w2c=w2cr, width=R, height=R,
                                                       backend=backend, background=1.0), repeats=3)
        print(f"render {N} Gaussians -> {Vr} x {R}^2, backend {backend}: {t * 1e3:.1f} ms")
    for k in KEYS:
        d = (outs["gsplat"][k] - outs["torch"][k]).abs()
        good = d.mean().item() < 1e-4 and d.max().item() < 2e-2
        ok &= good
        print(f"parity {k:8s}: max {d.max().item():.2e} mean {d.mean().item():.2e} {'ok' if good else 'FAIL'}")

    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        gs = model(x, K, w2c, prior).gaussians
    Kn, w2cn = cams(4, res, dev, offset=0.5)
    t, _ = cuda_time(lambda: gs.render(Kn, w2cn, res, res, backend="gsplat"), repeats=3)
    print(f"render the network's {gs.means.shape[1]} Gaussians -> 4 x {res}^2 with gsplat: {t * 1e3:.1f} ms")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
