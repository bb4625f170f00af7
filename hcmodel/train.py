"""The trainer: stages, AdamW + warm-up/cosine, bf16 autocast, DDP, checkpoints, logs, validation.

    from hcmodel.config import load_config
    from hcmodel.train import train
    summary = train(load_config("configs/demo.yaml"), "shards", "runs/demo")

Run under ``torchrun --nproc_per_node N -m hcmodel train ...`` for DDP (NCCL on CUDA, gloo on
CPU). The run folder holds config.yaml (resolved config), log.jsonl, tb/ (TensorBoard),
checkpoints/step_*.pt and summary.json. A run folder with checkpoints resumes from the latest
one. See docs/training.md.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from hcdata.shards import ShardReadError

from . import checkpoint as ckpt_mod
from .config import Config, save_config
from .data import ResumableSampler, ShardViews, check_data_config, make_loader, to_device
from .evaluate import evaluate_model
from .losses import Objective, RenderForward
from .lpips import lpips_from_config

LOG_KEYS = ("loss", "mse", "mask", "lpips", "dist", "seg", "grad_norm")


# ----------------------------------------------------------------------------------- pieces
@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def ddp(self) -> bool:
        return self.world > 1


def setup_distributed(device_pref: str = "auto") -> DistInfo:
    """Read torchrun's env (RANK, WORLD_SIZE, LOCAL_RANK), or a Slurm step's (hcmodel/slurm.py);
    init the process group if world > 1."""
    from .slurm import rendezvous

    os.environ.update(rendezvous(os.environ) or {})
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device_pref == "auto" else device_pref.startswith("cuda")
    if use_cuda:
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return DistInfo(rank, world, local, device)


def teardown_distributed(di: DistInfo) -> None:
    """End the process group this run started, every rank together. Left to interpreter exit,
    gloo's threads can outlive it and a rank dies with 'terminate called without an active
    exception' (exit -6) after a finished run."""
    if di.ddp and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on matrices / conv kernels only; none on norms, biases, gammas (1-D)."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]


def lr_factor(step: int, total: int, warmup: int, peak: float, floor: float) -> float:
    """Linear warm-up from peak/warmup to peak over ``warmup`` steps, cosine to ``floor`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    lr = floor + (peak - floor) * 0.5 * (1 + math.cos(math.pi * progress))
    return lr / peak


def stage_at(cfg: Config, step: int) -> tuple[int, int, int]:
    """(stage index, stage resolution, first step of the stage) for a global step."""
    start = 0
    for i, s in enumerate(cfg.train.stages):
        if step < start + s.iters:
            return i, s.resolution, start
        start += s.iters
    s = cfg.train.stages[-1]
    return len(cfg.train.stages) - 1, s.resolution, start - s.iters


def total_steps(cfg: Config) -> int:
    return sum(s.iters for s in cfg.train.stages)


def amp_context(cfg: Config, device: torch.device):
    """bf16 (or fp16) autocast on CUDA; fp32 on CPU (CPU autocast is slower than fp32 here).
    The rasterizer always runs in fp32 (Gaussians.render disables autocast)."""
    if device.type != "cuda" or cfg.train.precision == "fp32":
        return nullcontext()
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[cfg.train.precision]
    return torch.autocast("cuda", dtype=dtype)


def param_checksum(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


class NonFiniteParameters(RuntimeError):
    """An optimizer step made parameters NaN/Inf: the run stops and that state is never saved."""


def nonfinite_parameters(model: torch.nn.Module) -> list[str]:
    return [n for n, p in model.named_parameters() if p.requires_grad and not torch.isfinite(p).all()]


def _all_gather_object(obj, di: DistInfo) -> list:
    if not di.ddp:
        return [obj]
    out = [None] * di.world
    dist.all_gather_object(out, obj)
    return out


class RunLog:
    """log.jsonl (append), TensorBoard scalars/images, a rich progress bar; rank 0 only."""

    def __init__(self, out: Path, cfg: Config, enabled: bool, total: int, start: int):
        self.enabled = enabled
        self.jsonl = None
        self.tb = None
        self.progress = None
        if not enabled:
            return
        self.jsonl = open(out / "log.jsonl", "a", buffering=1)
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out / "tb"))
        except Exception as e:  # tensorboard missing: JSONL still has everything
            print(f"TensorBoard logging off: {e}")
        if cfg.train.progress:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)
            self.progress = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("loss {task.fields[loss]}"),
                                     TextColumn("{task.fields[its]} it/s"),
                                     TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
            self.progress.start()
            self.task = self.progress.add_task("train", total=total, completed=start,
                                               loss="-", its="-")

    def event(self, rec: dict) -> None:
        if self.jsonl is not None:
            self.jsonl.write(json.dumps(rec, allow_nan=True) + "\n")

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.tb is None:
            return
        for k, v in values.items():
            if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
                self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def image(self, tag: str, img: torch.Tensor, step: int) -> None:
        if self.tb is not None:
            self.tb.add_image(tag, img, step)

    def advance(self, step: int, loss: float | None, its: float | None) -> None:
        if self.progress is not None:
            kw = {}
            if loss is not None:
                kw.update(loss=f"{loss:.4f}", its=f"{its:.2f}")
            self.progress.update(self.task, completed=step, **kw)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
        if self.tb is not None:
            self.tb.close()
        if self.jsonl is not None:
            self.jsonl.close()


def preview_image(batch: dict, pred: dict, max_views: int = 4) -> torch.Tensor:
    """[3, rows*H, 4*W] uint8 grid for sample 0: per target row GT | render | seg pred | seg GT
    (first row's GT column replaced by the first input view)."""
    from hcdata.classes import colorize
    gt = batch["target_images"][0, :max_views].float().clamp(0, 1)
    rgb = pred["render"]["rgb"][0, :max_views].detach().float().clamp(0, 1)
    seg = pred["logits"][0, :max_views].detach().argmax(1).cpu().numpy().astype(np.uint8)
    lab = batch["target_labels"][0, :max_views].cpu().numpy().clip(0, 255).astype(np.uint8)
    rows = []
    for v in range(gt.shape[0]):
        cols = [gt[v], rgb[v],
                torch.from_numpy(colorize(seg[v])).permute(2, 0, 1).float().div(255).to(gt.device),
                torch.from_numpy(colorize(lab[v])).permute(2, 0, 1).float().div(255).to(gt.device)]
        rows.append(torch.cat(cols, 2))
    inp = batch["images"][0, 0].float().clamp(0, 1)
    grid = torch.cat(rows, 1).cpu()
    grid[:, :inp.shape[1], :inp.shape[2]] = inp.cpu()  # top-left: the input view
    return (grid * 255).round().to(torch.uint8)


# ----------------------------------------------------------------------------------- train
def train(cfg: Config, shards_dir: str | os.PathLike, out_dir: str | os.PathLike,
          resume: bool = True, log=print) -> dict:
    """Train (or resume) a run; returns the run summary (also written to summary.json)."""
    cfg.validate()
    check_data_config(cfg)
    if cfg.train.precision not in ("bf16", "fp16", "fp32"):
        raise ValueError(f"train.precision must be bf16|fp16|fp32, got {cfg.train.precision!r}")
    di = setup_distributed(cfg.train.device)
    out = Path(out_dir)
    say = log if di.main else (lambda *a, **k: None)
    if di.main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.yaml")
    device = di.device
    t_start = time.perf_counter()

    seed_everything(cfg.train.seed)  # identical init on every rank (DDP also broadcasts)
    if cfg.train.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS needs it to be exact
        torch.use_deterministic_algorithms(True, warn_only=True)
    from .network import HumanCrafter, count_parameters
    model = HumanCrafter(cfg).to(device)
    model.train()
    notes = []
    lp = lpips_from_config(cfg.loss, log=say)
    if cfg.loss.lpips > 0 and lp is None:
        notes.append("lpips term off: weights missing")
    if lp is not None:
        lp = lp.to(device)
    if cfg.loss.dist > 0 and model.dino is None:
        say("NOTE: loss.dist > 0 but model.use_dino is false: L_dist is off (no DINO target).")
        notes.append("dist term off: model.use_dino=false")
    # no DINO pass over the targets when L_dist is off (it is the costliest part of a CPU step)
    fwd = RenderForward(model, with_dino_target=cfg.loss.dist > 0)
    net = fwd
    if di.ddp:
        from torch.nn.parallel import DistributedDataParallel as DDP
        net = DDP(fwd, device_ids=[device.index] if device.type == "cuda" else None)

    tc = cfg.train
    fused = device.type == "cuda"
    opt = torch.optim.AdamW(param_groups(model, tc.weight_decay), lr=tc.lr, betas=tuple(tc.betas),
                            **({"fused": True} if fused else {}))
    total = total_steps(cfg)
    floor = tc.min_lr

    def schedule(step: int) -> float:
        return lr_factor(step, total, tc.warmup_steps, tc.lr, floor)

    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    step, resumed_from = 0, None
    latest, ck = ckpt_mod.load_latest_usable(out, "cpu", say) if resume else (None, None)
    rng_to_restore = None
    if latest is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step = int(ck["step"])
        rngs = ck.get("rng", [])
        if len(rngs) == di.world:
            rng_to_restore = rngs[di.rank]
        elif rngs:
            say(f"NOTE: checkpoint has RNG states of {len(rngs)} ranks, running {di.world}: "
                f"rank RNGs reseeded")
        resumed_from = str(latest)
        say(f"resumed from {latest} at step {step}")
    stop = min(total, tc.max_steps) if tc.max_steps else total

    objective = Objective(cfg.loss, lp)
    runlog = RunLog(out, cfg, di.main, stop, step)
    counts = count_parameters(model)
    runlog.event({"type": "start", "step": step, "total_steps": total, "stop_step": stop,
                  "world_size": di.world, "device": str(device), "resumed_from": resumed_from,
                  "parameters": counts, "notes": notes, "time": time.time()})
    say(f"model: {counts['trainable'] / 1e6:.2f} M trainable, {counts['frozen'] / 1e6:.2f} M frozen; "
        f"world {di.world} on {device}; steps {step} -> {stop} of {total}")

    train_shards = ShardViews(shards_dir, "train", cfg, cfg.data.resolution, train=True)
    infos = [train_shards.ss.info(sid) for sid in train_shards.scan_ids]
    no_body = sum("body_normal" not in i["passes"] and "body_depth" not in i["passes"] for i in infos)
    no_labels = sum(not i["labelled_views"] for i in infos)
    say(f"data: {len(infos)} train scans; {no_body} without a body prior"
        f"{' (fed zeros as the body input: `hcdata fit` then render gives them one)' if no_body else ''}, "
        f"{no_labels} without labelled views")
    has_val = False
    try:
        has_val = bool(train_shards.ss.scans("val"))
    except Exception:
        pass
    if rng_to_restore is not None:
        ckpt_mod.set_rng_state(rng_to_restore)

    loader_iter, cur_stage = None, None
    sums = {k: 0.0 for k in LOG_KEYS}
    cnts = {k: 0 for k in LOG_KEYS}
    skipped_total = 0
    corrupt_total = 0
    skipped_since = 0
    data_time = 0.0
    t_log, step_log = time.perf_counter(), step
    last_val, last_train, last_saved = None, None, None
    params = [p for p in model.parameters() if p.requires_grad]
    pred = batch = None

    def save(step_now: int) -> None:
        nonlocal last_saved
        if nonfinite_parameters(model):  # never reached (the step check stops first): belt and braces
            raise NonFiniteParameters(f"step {step_now}: refusing to checkpoint non-finite parameters")
        rngs = _all_gather_object(ckpt_mod.rng_state(), di)
        if di.main:
            state = {"model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "samples_seen": step_now * tc.batch_size,
                     "rng": rngs, "config": ckpt_mod.config_text(cfg),
                     "world_size": di.world, "skipped_steps": skipped_total}
            path = ckpt_mod.save_checkpoint(out, step_now, state, keep=tc.keep_ckpts)
            runlog.event({"type": "checkpoint", "step": step_now, "path": str(path)})
        if di.ddp:
            dist.barrier()
        last_saved = step_now

    def validate(step_now: int) -> dict:
        with amp_context(cfg, device):
            m = evaluate_model(model, cfg, train_shards.ss, "val", device, lpips=lp,
                               resolution=stage_at(cfg, max(step_now - 1, 0))[1],
                               max_scans=tc.val_scans or None, rank=di.rank, world=di.world)
        m.pop("confusion", None)
        runlog.event({"type": "val", "step": step_now, **m})
        runlog.scalars("val", m, step_now)
        lpips_txt = "n/a" if m["lpips"] != m["lpips"] else f"{m['lpips']:.3f}"  # NaN: no weights
        say(f"val @ {step_now}: PSNR {m['psnr']:.2f} SSIM {m['ssim']:.3f} LPIPS {lpips_txt} "
            f"mIoU {m['miou']:.3f} Acc {m['acc']:.3f}")
        return m

    try:
        while step < stop:
            si, res, _ = stage_at(cfg, step)
            if si != cur_stage:
                ds = ShardViews(train_shards.ss, "train", cfg, res, train=True)
                sampler = ResumableSampler(ds, num_replicas=di.world, rank=di.rank,
                                           seed=tc.seed, start=step * tc.batch_size)
                loader = make_loader(ds, tc.batch_size, cfg.data.num_workers, sampler,
                                     pin_memory=device.type == "cuda")
                loader_iter, cur_stage = iter(loader), si
                runlog.event({"type": "stage", "step": step, "stage": si, "resolution": res})
            t0 = time.perf_counter()
            try:
                batch = to_device(next(loader_iter), device)
            except ShardReadError as e:  # from a DataLoader worker: its text ends with ours
                msg = str(e).strip().splitlines()[-1].split("ShardReadError: ", 1)[-1]
                raise ShardReadError(f"{msg}; training stopped (data.on_corrupt=skip skips and counts "
                                     f"damaged samples)") from None
            data_time += time.perf_counter() - t0
            for msg in (m for ms in batch.pop("corrupt", []) for m in ms):  # data.on_corrupt=skip
                corrupt_total += 1
                say(f"WARNING: skipped a damaged sample ({corrupt_total} so far): {msg}")
                runlog.event({"type": "corrupt", "step": step, "error": msg})

            with amp_context(cfg, device):
                pred = net(batch)
                loss, terms = objective(pred, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tc.grad_clip > 0:
                gnorm = torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
            else:
                gnorm = torch.linalg.vector_norm(torch.stack(
                    [p.grad.detach().norm() for p in params if p.grad is not None]))
            # skip the update if the loss or any gradient is not finite, on every rank alike
            ok = (torch.isfinite(loss.detach()) & torch.isfinite(gnorm)).float()
            if di.ddp:
                dist.all_reduce(ok, op=dist.ReduceOp.MIN)
            if ok.item() > 0:
                opt.step()
                # A finite gradient can still push weights to Inf (e.g. lr * decay > 1): stop
                # before that state is used or saved; checkpoints hold only finite weights.
                bad = nonfinite_parameters(model)
                if bad:
                    raise NonFiniteParameters(
                        f"step {step + 1}: the update made {len(bad)} parameter tensors non-finite "
                        f"(e.g. {bad[0]}; train.lr={tc.lr:g} too high?): run stopped, not checkpointed; "
                        f"last checkpoint: {ckpt_mod.latest_checkpoint(out) if di.main else '-'}")
            else:
                skipped_total += 1
                skipped_since += 1
                opt.zero_grad(set_to_none=True)
            sched.step()
            step += 1

            terms = {**terms, "loss": loss.detach(), "grad_norm": gnorm.detach()}
            for k in LOG_KEYS:
                if k in terms and torch.isfinite(terms[k]):
                    sums[k] += float(terms[k])
                    cnts[k] += 1

            if step % max(1, tc.log_every) == 0 or step == stop:
                vec = torch.tensor([sums[k] for k in LOG_KEYS] + [cnts[k] for k in LOG_KEYS]
                                   + [data_time, skipped_since], dtype=torch.float64, device=device)
                if di.ddp:
                    dist.all_reduce(vec)
                n = len(LOG_KEYS)
                means = {k: (vec[i] / vec[n + i]).item() if vec[n + i] > 0 else math.nan
                         for i, k in enumerate(LOG_KEYS)}
                now = time.perf_counter()
                its = (step - step_log) / max(now - t_log, 1e-9)
                rec = {"type": "train", "step": step, "stage": si, "resolution": res,
                       "lr": sched.get_last_lr()[0], **means,
                       "skipped_steps": skipped_total, "it_s": its,
                       "samples_s": its * tc.batch_size * di.world,
                       "data_frac": float(vec[2 * n]) / di.world / max(now - t_log, 1e-9),
                       "time": time.time()}
                runlog.event(rec)
                runlog.scalars("train", {k: v for k, v in rec.items() if k not in ("type", "time")}, step)
                runlog.advance(step, means["loss"], its)
                last_train = rec
                sums = {k: 0.0 for k in LOG_KEYS}
                cnts = {k: 0 for k in LOG_KEYS}
                data_time, skipped_since = 0.0, 0
                t_log, step_log = now, step
            else:
                runlog.advance(step, None, None)

            if di.main and tc.image_every and step % tc.image_every == 0:
                runlog.image("train/input_gt_render_seg_segGT", preview_image(batch, pred), step)
            if has_val and tc.val_every and step % tc.val_every == 0:
                last_val = validate(step)
            if tc.ckpt_every and step % tc.ckpt_every == 0:
                save(step)
        if last_saved != step:
            save(step)
    finally:
        runlog.close()

    checks = _all_gather_object(param_checksum(model), di)
    summary = {"run_dir": str(out), "step": step, "total_steps": total, "stopped_early": step < total,
               "skipped_steps": skipped_total, "corrupt_samples": corrupt_total, "world_size": di.world, "resumed_from": resumed_from,
               "last_train": last_train, "last_val": last_val, "notes": notes,
               "checkpoint": str(ckpt_mod.latest_checkpoint(out)),
               "param_checksums": checks, "ranks_in_sync": len(set(checks)) == 1,
               "wall_s": time.perf_counter() - t_start}
    if di.main:
        (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True))
    teardown_distributed(di)
    return summary
