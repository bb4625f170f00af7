"""GPU check: the real thing on one CUDA device, in one command (see docs/training.md).

  python bench/gpu_check.py [--dino PATH] [--batch 1] [--steps 5]
  python bench/gpu_check.py --smoke-cpu        # the same code paths, tiny sizes, on the CPU

1. attention: outputs and gradients of every backend against the dense-mask reference in fp32
   at N = 2048 (asserted); then at the paper's stage-2 shape (2 views x 512², N = 8192 tokens,
   8 heads, value dim 64 + 48 pixel-align columns) in bf16: the kernel ``model.attention=auto``
   picks (FlexAttention with the relative bias as score_mod), its forward + backward time and
   peak memory beside the chunked path and the dense-mask SDPA it replaces; which SDPA kernels
   accept the no-bias variant (rel_pos_bias=false);
2. training steps of the default network at both stages (256² and 512², k_v = 2, batch
   --batch, bf16 autocast, gsplat, gradient checkpointing, the full objective without LPIPS
   weights, AdamW): step time, input tokens/s, peak CUDA memory;
3. gsplat against the CPU rasterizer (the torch backend on the CPU, float32): every output of a
   20k-Gaussian scene in 4 views at 256² (asserted), and gradients of a 2k-Gaussian scene
   (reported).
Exits non-zero if a parity check fails. Written without a GPU at hand: its CPU pieces run in
``--smoke-cpu`` (tests/test_gpu_check.py); the CUDA numbers are whatever this prints.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from hcmodel.attention import RelBias, attention, resolve_backend  # noqa: E402
from hcmodel.cameras import intrinsics, look_at_w2c  # noqa: E402
from hcmodel.config import load_config  # noqa: E402
from hcmodel.render import gsplat_available, rasterize  # noqa: E402

KEYS = ("rgb", "alpha", "depth", "normal", "features")


def cams(V, res, device, offset=0.0):
    focal = res / (2 * math.tan(math.radians(39.6) / 2))
    K = intrinsics(focal, res, res).expand(1, V, 3, 3).to(device)
    w2c = torch.stack([look_at_w2c((2.8 * math.sin(2 * math.pi * v / V + offset), 0.0,
                                    -2.8 * math.cos(2 * math.pi * v / V + offset)))
                       for v in range(V)])[None].to(device)
    return K, w2c


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, repeats=3):
    """(min seconds over ``repeats`` after one warm-up call, last output)."""
    out = fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return min(times), out


def peak_gib(device) -> str:
    if device.type != "cuda":
        return "n/a (CPU)"
    return f"{torch.cuda.max_memory_allocated() / 2**30:.2f} GiB"


def reset_peak(device):
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()


def rel_err(a, b) -> float:
    return float((a.float() - b.float()).norm() / b.float().norm().clamp_min(1e-12))


# ------------------------------------------------------------------------------ 1. attention
def check_attention(device, views=2, grid=64, heads=8, dqk=64, dv=112, dtype=torch.bfloat16,
                    backends=None, tol: float | None = None) -> bool:
    """Time each backend (forward + backward) and compare it with the dense-mask reference;
    with ``tol`` the relative errors are asserted (run that in fp32: in bf16 the mask itself
    is rounded), otherwise only reported."""
    N = views * grid * grid
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, heads, N, n, generator=g).to(device, dtype) for n in (dqk, dqk, dv))
    table = (0.5 * torch.randn(heads, 2 * grid - 1, 2 * grid - 1, generator=g)).to(device)
    vb = (0.5 * torch.randn(heads, 2, generator=g)).to(device)
    auto = resolve_backend("auto", device)
    backends = backends or (["flex", "chunked", "dense"] if device.type == "cuda" else ["chunked", "dense"])
    print(f"[attention] N = {N} tokens ({views} x {grid}²), {heads} heads, d {dqk}, dv {dv}, {dtype}; "
          f"model.attention=auto -> {auto}")
    results = {}
    w = torch.randn(1, heads, N, dv, generator=g).to(device, dtype)
    for name in backends:
        leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, table, vb)]

        def step():
            for t in leaves:
                t.grad = None
            rb = RelBias(leaves[3], leaves[4], views, grid, grid)
            out = attention(leaves[0], leaves[1], leaves[2], rb, name)
            (out.float() * w.float()).sum().backward()
            return out.detach(), [t.grad.detach().clone() for t in leaves]

        reset_peak(device)
        try:
            t, res = timed(step, device, repeats=2)
        except Exception as e:                      # report and go on: this is a survey
            print(f"  {name:8s}: failed ({type(e).__name__}: {str(e)[:160]})")
            continue
        results[name] = res
        print(f"  {name:8s}: forward + backward {t * 1e3:8.1f} ms, peak {peak_gib(device)}")
    ok = True
    ref = results.get("dense")
    for name, (out, grads) in results.items():
        if name == "dense" or ref is None:
            continue
        errs = [rel_err(out, ref[0])] + [rel_err(a, b) for a, b in zip(grads, ref[1])]
        good = tol is None or max(errs) < tol
        ok &= good
        verdict = "(reported)" if tol is None else ("ok" if good else "FAIL")
        print(f"  {name} vs dense mask: relative error out {errs[0]:.1e}, grads q/k/v/table/view "
              + " ".join(f"{e:.1e}" for e in errs[1:]) + f" {verdict}")
    if auto not in results and ref is not None:
        print(f"  the auto choice {auto!r} did not run: set model.attention=chunked")
        ok = False
    if device.type == "cuda" and tol is None:
        from torch.nn.attention import SDPBackend, sdpa_kernel
        for b in (SDPBackend.FLASH_ATTENTION, SDPBackend.CUDNN_ATTENTION,
                  SDPBackend.EFFICIENT_ATTENTION):
            try:
                with sdpa_kernel([b]):
                    attention(q, k, v, None)
                print(f"  no-bias SDPA (rel_pos_bias=false), dv {dv} != d {dqk}: {b.name} accepts")
            except RuntimeError as e:
                print(f"  no-bias SDPA: {b.name} refuses ({str(e).splitlines()[0][:100]})")
    return ok


# ---------------------------------------------------------------------- 2. training steps
def train_steps(device, res: int, batch: int, steps: int, overrides: list[str], label: str):
    from gpu_train_check import synthetic_batch

    from hcmodel.losses import Objective, RenderForward
    from hcmodel.network import HumanCrafter
    from hcmodel.train import amp_context, param_groups
    cfg = load_config(None, [f"data.resolution={res}", "data.k_v=2", "loss.lpips=0",
                             "model.grad_checkpointing=true", *overrides])
    torch.manual_seed(0)
    model = HumanCrafter(cfg).to(device).train()
    fwd, obj = RenderForward(model), Objective(cfg.loss)
    opt = torch.optim.AdamW(param_groups(model, cfg.train.weight_decay), lr=cfg.train.lr,
                            betas=tuple(cfg.train.betas), **({"fused": True} if device.type == "cuda" else {}))
    b = synthetic_batch(cfg, batch, res, device)
    times = []
    reset_peak(device)
    for i in range(steps + 2):                       # 2 warm-up steps (compile, gsplat JIT)
        sync(device)
        t = time.perf_counter()
        with amp_context(cfg, device):
            loss, terms = obj(fwd(b), b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        sync(device)
        if i >= 2:
            times.append(time.perf_counter() - t)
    step = statistics.median(times)
    tokens = batch * cfg.data.k_v * (res // cfg.model.patch_size) ** 2
    T = cfg.data.num_targets + cfg.data.num_label_views
    print(f"[train {label}] {res}², k_v 2, batch {batch}, {T} target views, "
          f"attention {resolve_backend(cfg.model.attention, device)}, rasterizer "
          f"{'gsplat' if device.type == 'cuda' and gsplat_available() else 'torch'}, precision "
          f"{cfg.train.precision if device.type == 'cuda' else 'fp32'}: step {step * 1e3:.0f} ms "
          f"(median of {len(times)}), {tokens / step:,.0f} input tokens/s, peak {peak_gib(device)}, "
          f"loss {loss.item():.3f}")
    del model, opt, fwd
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return step


# ------------------------------------------------------------------ 3. gsplat vs CPU raster
def random_scene(N, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(means=(torch.rand(1, N, 3, generator=g) - 0.5) * torch.tensor([0.6, 1.8, 0.4]),
                quats=torch.nn.functional.normalize(torch.randn(1, N, 4, generator=g), dim=-1),
                scales=torch.rand(1, N, 3, generator=g) * 0.02 + 0.002,
                opacities=torch.rand(1, N, generator=g),
                colors=torch.randn(1, N, 16, 3, generator=g) * 0.3,
                features=torch.randn(1, N, 32, generator=g))


def raster_parity(device, backend: str, N=20000, R=256, V=4, N_grad=2000, R_grad=128) -> bool:
    """``backend`` on ``device`` against the torch backend on the CPU."""
    sc = random_scene(N)
    Kc, wc = cams(V, R, torch.device("cpu"), offset=0.3)
    t_cpu, ref = timed(lambda: rasterize(**sc, K=Kc, w2c=wc, width=R, height=R, backend="torch",
                                         background=1.0), torch.device("cpu"), repeats=1)
    scd = {k: v.to(device) for k, v in sc.items()}
    t_dev, out = timed(lambda: rasterize(**scd, K=Kc.to(device), w2c=wc.to(device), width=R,
                                         height=R, backend=backend, background=1.0), device)
    print(f"[raster] {N} Gaussians -> {V} x {R}²: CPU torch backend {t_cpu * 1e3:.0f} ms, "
          f"{backend} on {device.type} {t_dev * 1e3:.1f} ms")
    ok = True
    for k in KEYS:
        d = (out[k].float().cpu() - ref[k]).abs()
        good = d.mean().item() < 1e-4 and d.max().item() < 2e-2
        ok &= good
        print(f"  parity {k:8s}: max {d.max().item():.2e} mean {d.mean().item():.2e} "
              f"{'ok' if good else 'FAIL'}")
    # gradients (reported, not asserted: the kernels clamp and cull slightly differently)
    sc = random_scene(N_grad, seed=1)
    Kc, wc = cams(1, R_grad, torch.device("cpu"), offset=0.1)
    w = torch.randn(1, 1, 3 + 1 + 32, R_grad, R_grad, generator=torch.Generator().manual_seed(2))
    grads = []
    for dev, be in ((torch.device("cpu"), "torch"), (device, backend)):
        leaves = {k: v.detach().clone().to(dev).requires_grad_(True) for k, v in sc.items()}
        o = rasterize(**leaves, K=Kc.to(dev), w2c=wc.to(dev), width=R_grad, height=R_grad,
                      backend=be)
        (torch.cat([o["rgb"], o["alpha"], o["features"]], 2) * w.to(dev)).sum().backward()
        grads.append({k: v.grad.detach().float().cpu().clone() for k, v in leaves.items()})
    print(f"  gradients {backend} vs CPU ({N_grad} Gaussians, {R_grad}², rgb+alpha+features), "
          "relative error: " + ", ".join(f"{k} {rel_err(grads[1][k], grads[0][k]):.1e}" for k in sc))
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dino", default=os.environ.get("HC_DINO_WEIGHTS"))
    ap.add_argument("--batch", type=int, default=1, help="samples per step (paper: not given)")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per stage")
    ap.add_argument("--smoke-cpu", action="store_true",
                    help="run every section on the CPU at tiny sizes (no gsplat; the dense "
                         "rasterizer stands in for it)")
    args = ap.parse_args(argv)
    dino = [f"model.dino_weights={args.dino}"] if args.dino else ["model.dino_random_init=true"]
    if args.smoke_cpu:
        dev = torch.device("cpu")
        ok = check_attention(dev, views=2, grid=4, heads=2, dqk=16, dv=24, dtype=torch.float64,
                             tol=1e-6)
        train_steps(dev, 16, 1, 1, ["preset=tiny", *dino], "smoke")
        ok &= raster_parity(dev, "dense", N=300, R=24, V=2, N_grad=100, R_grad=16)
        print("smoke-cpu:", "ok" if ok else "FAIL")
        return 0 if ok else 1
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device (use --smoke-cpu to exercise the code on the CPU)")
        return 2
    dev = torch.device("cuda")
    print(f"device {torch.cuda.get_device_name()}, torch {torch.__version__}, "
          f"gsplat available: {gsplat_available()}, DINO weights: {args.dino or 'random'}")
    ok = check_attention(dev, grid=32, dtype=torch.float32, tol=1e-3)     # parity, fp32
    check_attention(dev)                                                 # stage-2 size, bf16
    for res, label in ((256, "stage 1"), (512, "stage 2")):
        train_steps(dev, res, args.batch, args.steps, dino, label)
    if gsplat_available():
        ok &= raster_parity(dev, "gsplat")
    else:
        print("gpu_check: gsplat not importable; parity not checked")
        ok = False
    print("gpu_check:", "ok" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
