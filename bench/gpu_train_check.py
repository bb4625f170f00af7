"""GPU check: ~2 minutes of training the default config at 256² on one CUDA device.

    python bench/gpu_train_check.py [--seconds 120] [--batch 8] [--res 256] [--shards DIR]
                                    [--set model.grad_checkpointing=true ...]

Prints it/s, samples/s, input tokens/s (batch x k_v x (res/P)² per step), peak CUDA memory,
the loss trend and skipped steps, with bf16 autocast (rasterizer fp32) and gsplat if importable.
Data: ``--shards`` (real packed shards, resized on load) or, by default, synthetic batches of the
right shapes with the rig's cameras (no renderer needed; throughput only, the loss is meaningless).
DINOv2: model.dino_weights / HC_DINO_WEIGHTS if set, else random weights (said so).
Not part of the test suite: run it by hand on a CUDA machine.
"""
from __future__ import annotations

import argparse
import math
import time

import torch


def synthetic_batch(cfg, batch: int, res: int, device) -> dict:
    from hcmodel.infer import preset_camera
    k_v = cfg.data.k_v
    T = cfg.data.num_targets + cfg.data.num_label_views
    g = torch.Generator().manual_seed(0)

    def cams(n, start):
        Ks, ws = zip(*[preset_camera(f"full_{(start + 3 * i) % 12:03d}", res) for i in range(n)])
        return torch.stack(Ks)[None].expand(batch, -1, -1, -1), torch.stack(ws)[None].expand(batch, -1, -1, -1)

    K, w2c = cams(k_v, 0)
    tK, tw2c = cams(T, 1)
    lab = torch.randint(0, cfg.model.num_classes, (batch, T, res, res), generator=g)
    lab[:, : cfg.data.num_targets] = 255
    b = {"images": torch.rand(batch, k_v, 3, res, res, generator=g), "K": K, "w2c": w2c,
         "body_prior": torch.rand(batch, k_v, cfg.model.prior_channels, res, res, generator=g) * 2 - 1,
         "target_images": torch.rand(batch, T, 3, res, res, generator=g),
         "target_alpha": (torch.rand(batch, T, 1, res, res, generator=g) > 0.5).float(),
         "target_K": tK, "target_w2c": tw2c, "target_labels": lab}
    return {k: v.contiguous().to(device) for k, v in b.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=120)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--shards", default=None)
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("needs a CUDA device")
    from hcmodel.attention import resolve_backend
    from hcmodel.config import load_config
    from hcmodel.losses import Objective, RenderForward
    from hcmodel.network import HumanCrafter, count_parameters
    from hcmodel.render import gsplat_available
    from hcmodel.train import amp_context, param_groups

    over = [f"data.resolution={a.res}", "loss.lpips=0", *a.set]
    cfg = load_config(None, over)
    if not cfg.model.resolve_dino_weights():
        print("DINOv2 weights not set: random DINO weights (throughput is the same)")
        cfg.model.dino_random_init = True
    dev = torch.device("cuda")
    torch.manual_seed(0)
    model = HumanCrafter(cfg).to(dev)
    model.train()
    fwd, obj = RenderForward(model), Objective(cfg.loss)
    opt = torch.optim.AdamW(param_groups(model, cfg.train.weight_decay), lr=cfg.train.lr,
                            betas=tuple(cfg.train.betas), fused=True)
    print(f"{torch.cuda.get_device_name()}, gsplat {'yes' if gsplat_available() else 'NO (torch rasterizer)'}, "
          f"params {count_parameters(model)}, res {a.res}², batch {a.batch}, precision {cfg.train.precision}, "
          f"grad_checkpointing {cfg.model.grad_checkpointing}, attention "
          f"{resolve_backend(cfg.model.attention, dev)}")

    if a.shards:
        from hcmodel.data import ResumableSampler, ShardViews, make_loader, to_device
        ds = ShardViews(a.shards, "train", cfg, a.res)
        it = iter(make_loader(ds, a.batch, cfg.data.num_workers, ResumableSampler(ds), pin_memory=True))
        get = lambda: to_device(next(it), dev)  # noqa: E731
    else:
        fixed = synthetic_batch(cfg, a.batch, a.res, dev)
        get = lambda: fixed  # noqa: E731

    torch.cuda.reset_peak_memory_stats()
    losses, skipped, steps = [], 0, 0
    t0 = time.perf_counter()
    t_warm = None
    while time.perf_counter() - t0 < a.seconds:
        b = get()
        with amp_context(cfg, dev):
            loss, _ = obj(fwd(b), b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        if torch.isfinite(loss) and torch.isfinite(gn):
            opt.step()
        else:
            skipped += 1
        steps += 1
        if steps == 3:                       # first steps: cudnn / gsplat JIT warm-up
            torch.cuda.synchronize()
            t_warm, s_warm = time.perf_counter(), steps
        if steps % 10 == 0:
            losses.append(float(loss))
    torch.cuda.synchronize()
    dt = time.perf_counter() - (t_warm or t0)
    n = steps - (s_warm if t_warm else 0)
    its = n / dt
    grid = (a.res // cfg.model.patch_size) ** 2
    print(f"steps {steps} (timed {n}), {its:.2f} it/s, {its * a.batch:.1f} samples/s, "
          f"{its * a.batch * cfg.data.k_v * grid:,.0f} input tokens/s")
    print(f"peak CUDA memory {torch.cuda.max_memory_allocated() / 2 ** 30:.2f} GiB "
          f"(reserved {torch.cuda.max_memory_reserved() / 2 ** 30:.2f} GiB), skipped steps {skipped}")
    if losses:
        print("loss every 10 steps:", " ".join(f"{v:.3f}" for v in losses[:12]),
              "..." if len(losses) > 12 else "", f"last {losses[-1]:.3f}")
    if any(math.isnan(v) for v in losses):
        print("WARNING: NaN losses")


if __name__ == "__main__":
    main()
