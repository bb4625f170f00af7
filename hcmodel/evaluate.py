"""Evaluation on a split of a shards folder: the paper's table row (PSNR, SSIM, LPIPS, mIoU, mAcc)
plus overall and foreground pixel accuracy.

    from hcmodel.evaluate import evaluate
    metrics = evaluate("runs/demo", "shards", split="val")     # checkpoint file or run folder

Per val scan: the fixed input views (``data.eval_input_views``, first k_v), targets = every
``data.eval_view_stride``-th view of ``data.target_tiers`` plus every labelled view (inputs
excluded); PSNR/SSIM/LPIPS over all target views (rendered on a black background, like the
data), mIoU/accuracies over the labelled pixels of the labelled target views. The resolution is
the last training stage's unless given.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch

from .config import Config
from .data import ShardViews, collate, to_device
from .losses import RenderForward
from .metrics import IGNORE, MetricAccumulator, majority_baseline, segmentation_scores

TABLE_KEYS = ("psnr", "ssim", "lpips", "miou", "macc", "acc", "acc_fg")


def _autocast(device: torch.device, cfg: Config):
    enabled = device.type == "cuda" and cfg.train.precision in ("bf16", "fp16")
    dtype = torch.bfloat16 if cfg.train.precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype, enabled=enabled)


@torch.no_grad()
def evaluate_model(model, cfg: Config, shards, split: str = "val", device="cpu", lpips=None,
                   resolution: int | None = None, max_scans: int | None = None, rank: int = 0,
                   world: int = 1, target_chunk: int = 4, reduce: bool = True) -> dict:
    """Metrics of ``model`` on ``split``; with world > 1 each rank takes scans[rank::world] and
    the sums are all-reduced (every rank returns the same dict)."""
    device = torch.device(device)
    res = resolution or cfg.train.stages[-1].resolution
    ds = ShardViews(shards, split, cfg, res, train=False, max_scans=max_scans)
    acc = MetricAccumulator(cfg.model.num_classes, lpips=lpips)
    was_training = model.training
    model.eval()
    fwd = RenderForward(model, with_dino_target=False)
    for i in range(rank, len(ds), world):
        batch = to_device(collate([ds[i]]), device)
        with _autocast(device, cfg):
            pred = fwd(batch, target_chunk=target_chunk)
        acc.add_images(pred["render"]["rgb"].float(), batch["target_images"])
        labels = batch["target_labels"]
        if (labels != IGNORE).any():
            acc.add_segmentation(pred["logits"].float().argmax(2), labels)
    model.train(was_training)
    if world > 1 and reduce and torch.distributed.is_initialized():
        vec = torch.tensor([acc.sums["psnr"], acc.sums["ssim"], acc.sums["lpips"], acc.count],
                           dtype=torch.float64, device=device)
        conf = acc.conf.to(device)
        torch.distributed.all_reduce(vec)
        torch.distributed.all_reduce(conf)
        acc.sums = dict(zip(("psnr", "ssim", "lpips"), vec[:3].tolist()))
        acc.count = int(vec[3])
        acc.conf = conf.cpu()
    out = acc.result()
    out["n_scans"] = len(ds)
    out["resolution"] = res
    out["confusion"] = acc.conf.tolist()
    return out


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table rows in the paper's column order (PSNR↑ SSIM↑ LPIPS↓ mIoU↑ mAcc↑), then
    the two pixel accuracies: over all labelled pixels (Background included) and over
    foreground (non-Background) pixels only."""
    lines = ["| run | PSNR ↑ | SSIM ↑ | LPIPS ↓ | mIoU ↑ | mAcc (class mean) ↑ | "
             "pixel Acc (all) ↑ | pixel Acc (foreground) ↑ |", "|---|---|---|---|---|---|---|---|"]
    for name, m in rows.items():
        def f(k, d):
            v = m.get(k, math.nan)
            return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{d}f}"
        lines.append(f"| {name} | " + " | ".join(f(k, 3) for k in TABLE_KEYS) + " |")
    return "\n".join(lines)


def evaluate(ckpt: str | os.PathLike, shards_dir: str | os.PathLike, split: str = "val",
             overrides: list[str] = (), device: str = "auto", resolution: int | None = None,
             max_scans: int | None = None, out_json: str | os.PathLike | None = None,
             log=print) -> dict:
    """Evaluate a checkpoint (file or run folder); returns the metrics dict (and writes it to
    ``out_json``, default ``<run>/metrics_<split>.json`` next to the checkpoints)."""
    from .checkpoint import load_model, resolve_checkpoint
    from .lpips import lpips_from_config
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    path = resolve_checkpoint(ckpt)
    model, cfg, ck = load_model(path, overrides, device=device)
    lp = lpips_from_config(cfg.loss, log=log) if cfg.loss.lpips > 0 else None
    if lp is None and cfg.loss.lpips <= 0:  # an eval still wants LPIPS when weights are there
        try:
            from .lpips import load_lpips
            lp = load_lpips(cfg.loss.lpips_vgg_weights, cfg.loss.lpips_lin_weights,
                            random_init=cfg.loss.lpips_random_init)
        except FileNotFoundError as e:
            log(f"LPIPS metric off: {e}")
    if lp is not None:
        lp = lp.to(device)
    m = evaluate_model(model, cfg, shards_dir, split, device, lpips=lp, resolution=resolution,
                       max_scans=max_scans)
    conf = torch.tensor(m["confusion"])
    if conf.sum() > 0:
        maj = int(conf.sum(1).argmax())
        base = majority_baseline(conf, maj)
        m["majority_class"] = maj
        m["majority_miou"], m["majority_acc"] = base["miou"], base["acc"]
        m["majority_macc"], m["majority_acc_fg"] = base["macc"], base["acc_fg"]
    m["iou_per_class"] = segmentation_scores(conf)["iou"]
    m["checkpoint"] = str(path)
    m["step"] = int(ck["step"])
    m["split"] = split
    if out_json is None:
        out_json = path.parent.parent / f"metrics_{split}.json"
    Path(out_json).write_text(json.dumps(m, indent=1, allow_nan=True))
    m["metrics_json"] = str(out_json)
    return m
