"""Forward+backward time of the tiny and the default HumanCrafter on CPU (random DINO weights).

The default network runs at 128^2 x 2 views on CPU (256^2 is the paper's first stage; it
works but takes long on 2 cores). Each timing includes rendering 2 novel views and the
semantic head. Run: .venv/bin/python bench/bench_model.py
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hcmodel.cameras import intrinsics, look_at_w2c  # noqa: E402
from hcmodel.config import load_config  # noqa: E402
from hcmodel.network import HumanCrafter, count_parameters  # noqa: E402


def cams(V, res, offset=0.0):
    focal = res / (2 * math.tan(math.radians(39.6) / 2))
    K = intrinsics(focal, res, res).expand(1, V, 3, 3)
    w2c = torch.stack([look_at_w2c((2.8 * math.sin(a + offset), 0.0, -2.8 * math.cos(a + offset)))
                       for a in [2 * math.pi * v / V for v in range(V)]])[None]
    return K, w2c


def step(model, res, V):
    K, w2c = cams(V, res)
    Kn, w2cn = cams(2, res, offset=0.7)
    x = torch.rand(1, V, 3, res, res)
    prior = torch.randn(1, V, model.cfg.prior_channels, res, res)
    t0 = time.perf_counter()
    out = model(x, K, w2c, prior)
    t1 = time.perf_counter()
    r = out.gaussians.render(Kn, w2cn, res, res, background=1.0)
    head = model.semantic_head(r["features"])
    loss = r["rgb"].mean() + r["alpha"].mean() + head["logits"].mean() + head["dino"].mean()
    t2 = time.perf_counter()
    loss.backward()
    t3 = time.perf_counter()
    model.zero_grad(set_to_none=True)
    return t1 - t0, t2 - t1, t3 - t2


def bench(name, overrides, res, V, repeats):
    torch.manual_seed(0)
    model = HumanCrafter(load_config(None, ["model.dino_random_init=true", *overrides]))
    n = count_parameters(model)
    step(model, res, V)  # warm-up
    best = min((step(model, res, V) for _ in range(repeats)), key=sum)
    print(f"{name:8s} {res}x{res} x {V} views: network fwd {best[0] * 1e3:8.1f} ms, render+head "
          f"{best[1] * 1e3:7.1f} ms, backward {best[2] * 1e3:8.1f} ms, total {sum(best) * 1e3:8.1f} ms "
          f"| params trainable {n['trainable'] / 1e6:.2f}M + frozen DINO {n['frozen'] / 1e6:.2f}M")
    return sum(best)


def main():
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; min of repeats")
    tiny = bench("tiny", ["preset=tiny"], 16, 2, 5)
    default = bench("default", [], 128, 2, 2)
    print(f"default / tiny time ratio: {default / tiny:.0f}x")


if __name__ == "__main__":
    main()
