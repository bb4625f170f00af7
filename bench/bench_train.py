"""Training throughput of the tiny config on CPU, and whether the data loader keeps up.

    .venv/bin/python bench/bench_train.py [--res 32] [--batch 2] [--steps 20] [--workers 2]

Measures (one run, same process):
  step      forward + render + loss + backward + AdamW on pre-loaded batches -> s/step, samples/s
  loader    the training DataLoader (hcdata shards, resize on load, ``--workers`` processes)
            drained alone -> samples/s
and prints loader_samples_per_s / step_samples_per_s (> 1: the loader is not the bottleneck;
during training it also overlaps with the step, in worker processes).
Data: the built-in synthetic humans (hcmodel.data.sample_shards, rendered at 64², cached in
--work). Noise on the shared 2-core machine is large (±30 % and more): run it twice.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "hcmodel_bench_samples")
    ap.add_argument("--set", action="append", default=[], help="extra config overrides")
    a = ap.parse_args()

    from hcmodel.config import tiny_config
    from hcmodel.data import ResumableSampler, ShardViews, make_loader
    from hcmodel.losses import Objective, RenderForward
    from hcmodel.network import HumanCrafter
    from hcmodel.train import param_groups

    shards = __import__("hcmodel.data", fromlist=["sample_shards"]).sample_shards(a.work, 6, 64)
    cfg = tiny_config([f"data.resolution={a.res}", f"train.batch_size={a.batch}",
                       f"data.num_workers={a.workers}", "loss.lpips=0", *a.set])
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, res {a.res}², batch {a.batch}, "
          f"k_v {cfg.data.k_v}, targets {cfg.data.num_targets}+{cfg.data.num_label_views} labelled")

    ds = ShardViews(shards, "train", cfg, a.res)
    # -- loader alone
    loader = make_loader(ds, a.batch, a.workers, ResumableSampler(ds, seed=0))
    it = iter(loader)
    next(it)                                     # worker start-up is not throughput
    n_batches = max(10, a.steps)
    t = time.perf_counter()
    for _ in range(n_batches):
        next(it)
    loader_sps = n_batches * a.batch / (time.perf_counter() - t)
    del it, loader

    # -- training step alone (batches pre-loaded)
    torch.manual_seed(0)
    model = HumanCrafter(cfg)
    model.train()
    fwd, obj = RenderForward(model), Objective(cfg.loss)
    opt = torch.optim.AdamW(param_groups(model, 0.05), lr=5e-4, betas=(0.9, 0.95))
    it = iter(make_loader(ds, a.batch, 0, ResumableSampler(ds, seed=1)))
    batches = [next(it) for _ in range(4)]
    times = []
    for i in range(a.steps + 2):
        b = batches[i % len(batches)]
        t = time.perf_counter()
        loss, _ = obj(fwd(b), b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        times.append(time.perf_counter() - t)
    times = sorted(times[2:])                    # drop warm-up steps
    step_s = times[len(times) // 2]              # median: robust to the machine's noise
    step_sps = a.batch / step_s
    print(f"step: median {step_s * 1000:.0f} ms (min {times[0] * 1000:.0f}, max {times[-1] * 1000:.0f}), "
          f"{1 / step_s:.2f} it/s, {step_sps:.2f} samples/s")
    print(f"loader ({a.workers} workers): {loader_sps:.1f} samples/s")
    print(f"loader_samples_per_s / step_samples_per_s = {loader_sps / step_sps:.1f}")


if __name__ == "__main__":
    main()
