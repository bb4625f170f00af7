"""The default network at the paper's scale on CPU: peak memory and time per pass, before/after.

    python bench/bench_scale.py                      # the whole table (about 30 min on 2 cores)
    python bench/bench_scale.py --res 512 --views 2 --modes fwd --attention chunked

Each case runs in its own subprocess (peak RSS = the child's VmHWM, so cases cannot inherit
each other's peaks) with an address-space cap (--budget-gb, default 20 GiB: this machine has 23 GiB
shared with other jobs). Cases:
  attention  dense   = the dense [heads, N, N] SDPA mask per block (before issue 14; now only
                       the test reference, ``model.attention=dense``)
             chunked = the bias gathered per query block inside the attention (CPU default)
  mode       fwd     = no-grad forward (DINO included, random weights)
             fwdbwd  = forward + backward with per-block gradient checkpointing (the training
                       setting); loss = a mean over all Gaussian parameters (network only: no
                       rasterizer or LPIPS; those are in bench_model.py / gpu_check.py)
Dense cases whose masks alone exceed the budget are not run (the line says so).

From the chunked fwdbwd rows the activation memory per token (slope of peak-above-model over N,
least squares) is projected to the paper's two stages (256² and 512², k_v = 2, batch 1) on a
GPU: fp32 params + grads + AdamW moments of the trainable weights + frozen DINO + slope x N.
That projection is fp32 (the measured dtype); bf16 autocast stores most activations at half size.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HEADS, BLOCKS, P = 8, 12, 8


def _status_kb(field: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(field)


def run_case(res: int, views: int, attention: str, mode: str) -> dict:
    import torch

    from hcmodel.cameras import intrinsics, look_at_w2c
    from hcmodel.config import load_config
    from hcmodel.network import HumanCrafter, count_parameters

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    grad = mode == "fwdbwd"
    cfg = load_config(None, ["model.dino_random_init=true", f"model.attention={attention}",
                             f"model.grad_checkpointing={str(grad).lower()}"])
    torch.manual_seed(0)
    model = HumanCrafter(cfg)
    model.train(grad)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, res, res, generator=g)
    prior = torch.rand(1, views, 3, res, res, generator=g) * 2 - 1
    K = intrinsics(1.2 * res, res, res).expand(1, views, 3, 3).clone()
    w2c = torch.stack([look_at_w2c((2.8 * float(torch.sin(a)), 0.2, -2.8 * float(torch.cos(a))))
                       for a in torch.linspace(0, 3.1416, views + 1)[:-1]])[None]
    before_kb = _status_kb("VmRSS")
    t0 = time.perf_counter()
    if grad:
        out = model(images, K, w2c, prior).gaussians
        # what the forward alone reached, in case backward runs past the time limit
        print("PARTIAL", json.dumps({"forward_seconds": time.perf_counter() - t0,
                                     "forward_peak_mib": _status_kb("VmHWM") / 1024,
                                     "model_mib": before_kb / 1024}), flush=True)
        loss = sum(t.float().mean() for t in out.as_dict().values())
        loss.backward()
    else:
        with torch.no_grad():
            model(images, K, w2c, prior)
    seconds = time.perf_counter() - t0
    peak_kb = _status_kb("VmHWM")
    return {"res": res, "views": views, "attention": attention, "mode": mode,
            "tokens": views * (res // P) ** 2, "seconds": seconds,
            "peak_mib": peak_kb / 1024, "model_mib": before_kb / 1024,
            "above_model_mib": (peak_kb - before_kb) / 1024,
            "trainable": count_parameters(model)["trainable"],
            "frozen": count_parameters(model)["frozen"]}


def spawn(res, views, attention, mode, budget_gb: float, timeout: float) -> dict:
    """One case in a child process under an address-space cap."""
    code = (f"import resource, json, sys; sys.path.insert(0, {str(ROOT)!r});"
            f"lim = int({budget_gb} * 2**30); resource.setrlimit(resource.RLIMIT_AS, (lim, lim));"
            f"from bench.bench_scale import run_case;"
            f"print('RESULT', json.dumps(run_case({res}, {views}, {attention!r}, {mode!r})))")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=timeout, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        part = [json.loads(line[8:]) for line in out.splitlines() if line.startswith("PARTIAL ")]
        extra = ""
        if part:
            extra = (f"; its forward took {part[0]['forward_seconds']:.0f} s and peaked at "
                     f"{part[0]['forward_peak_mib'] / 1024:.2f} GiB")
        return {"error": f"over {timeout:.0f} s{extra}", **(part[0] if part else {})}
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    tail = (p.stderr.strip().splitlines() or ["?"])[-1]
    if "allocate" in tail or "MemoryError" in tail or p.returncode in (-9, 137):
        return {"error": f"out of memory under the {budget_gb:g} GiB cap"}
    return {"error": tail[:200]}


def dense_mask_gb(tokens: int, mode: str) -> float:
    """The dense masks that are alive at once: one in a no-grad forward, all BLOCKS in
    training (each is an input the block's checkpoint keeps)."""
    one = HEADS * tokens * tokens * 4 / 2**30
    return one * (BLOCKS if mode == "fwdbwd" else 1)


def project(rows: list[dict]) -> list[str]:
    pts = [(r["tokens"], r["above_model_mib"]) for r in rows
           if "error" not in r and r.get("attention") == "chunked" and r.get("mode") == "fwdbwd"]
    if len(pts) < 2:
        return ["(projection needs two chunked fwdbwd rows)"]
    n = len(pts)
    mx = sum(x for x, _ in pts) / n
    my = sum(y for _, y in pts) / n
    slope = sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)
    icpt = my - slope * mx
    r0 = next(r for r in rows if "trainable" in r)
    static_mib = (r0["trainable"] * 16 + r0["frozen"] * 4) / 2**20   # fp32 w, g, 2 Adam moments
    out = [f"activation memory per token (fwd+bwd, fp32, checkpointed): {slope * 1024:.1f} KiB "
           f"+ {icpt:.0f} MiB fixed (least squares over {n} rows)",
           f"weights + grads + AdamW moments + frozen DINO: {static_mib:.0f} MiB",
           "| stage | tokens (k_v = 2, batch 1) | projected GPU memory, fp32 activations |",
           "|---|---|---|"]
    for name, res in (("1: 80K iters @ 256²", 256), ("2: 20K iters @ 512²", 512)):
        tokens = 2 * (res // P) ** 2
        out.append(f"| {name} | {tokens} | {(static_mib + icpt + slope * tokens) / 1024:.2f} GiB |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--views", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--attention", nargs="+", default=["dense", "chunked"])
    ap.add_argument("--modes", nargs="+", default=["fwd", "fwdbwd"])
    ap.add_argument("--budget-gb", type=float, default=20.0, help="address-space cap, GiB")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    ap.add_argument("--json", type=Path, help="also write all rows here")
    args = ap.parse_args(argv)
    rows = []
    print("| res | k_v | tokens | attention | pass | time | peak RSS | above model |")
    print("|---|---|---|---|---|---|---|---|")
    for res in args.res:
        for views in args.views:
            for mode in args.modes:
                for att in args.attention:
                    tokens = views * (res // P) ** 2
                    if att == "dense" and dense_mask_gb(tokens, mode) > args.budget_gb:
                        r = {"error": f"not run: the dense masks alone are "
                                      f"{dense_mask_gb(tokens, mode):.1f} GiB"}
                    else:
                        r = spawn(res, views, att, mode, args.budget_gb, args.timeout)
                    r.update(res=res, views=views, attention=att, mode=mode, tokens=tokens)
                    rows.append(r)
                    if "error" in r:
                        print(f"| {res}² | {views} | {tokens} | {att} | {mode} | {r['error']} | | |")
                    else:
                        print(f"| {res}² | {views} | {tokens} | {att} | {mode} | {r['seconds']:.1f} s "
                              f"| {r['peak_mib'] / 1024:.2f} GiB | {r['above_model_mib'] / 1024:.2f} GiB |")
                    sys.stdout.flush()
    pairs = {}
    for r in rows:
        if "error" not in r:
            pairs.setdefault((r["res"], r["views"], r["mode"]), {})[r["attention"]] = r
    for key, d in sorted(pairs.items()):
        if "dense" in d and "chunked" in d:
            print(f"{key[0]}² k_v={key[1]} {key[2]}: chunked / dense peak RSS "
                  f"{d['chunked']['peak_mib'] / d['dense']['peak_mib']:.2f}x, time "
                  f"{d['chunked']['seconds'] / d['dense']['seconds']:.2f}x")
    for line in project(rows):
        print(line)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
