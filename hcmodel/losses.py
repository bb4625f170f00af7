"""The multi-task objective (paper eq. "final loss") and the forward pass it is computed on.

    L = E_targets[ MSE(I^, I) + λ_m MSE(M^, M) + λ_p LPIPS(I^, I) + λ_dist (1 - cos(f^, f)) ]
        + λ_seg CE(S^, S) over labelled pixels of labelled target views only

f = frozen DINOv2 features of the ground-truth target view on the model's token grid (h x w);
f^ = the rendered semantic features, area-pooled to h x w, then projected to DINO space by the
semantic head's bias-free linear map (pooling and a linear map commute, so this equals pooling
the full-resolution projection at 1/P² of the memory). The rendered features are
alpha-premultiplied, so a token covered a fraction c of its area holds ~c x a feature and
cosine's gradient grows as 1/c; L_dist is therefore a mean over tokens weighted by c = the
ground truth alpha pooled to the token (empty tokens drop out, edge tokens count by area).
Class logits are computed at full resolution. Renders drop Gaussians below model.min_opacity. A term whose weight is 0 or whose input is missing (no labels in the batch, no DINO)
still adds 0 x its output so every parameter gets a gradient (DDP needs no unused-parameter scan).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .lpips import ensure_min_size

IGNORE = 255


class RenderForward(nn.Module):
    """model + rasterizer + semantic heads in one module (what DDP wraps).

    forward(batch) -> {"render": rasterizer outputs over the target views, "logits"
    [B,T,C,H,W], "dino_pred" [B,T,384,h,w], "dino_target" (or None), "output": ModelOutput}.
    """

    def __init__(self, model: nn.Module, with_dino_target: bool = True):
        super().__init__()
        self.model = model
        self.with_dino_target = with_dino_target

    def forward(self, batch: dict, target_chunk: int | None = None) -> dict:
        m = self.model
        cfg = m.cfg
        prior = batch.get("body_prior")
        if prior is not None and prior.shape[2] == 0:
            prior = None
        out = m(batch["images"], batch["K"], batch["w2c"], prior)
        H, W = batch["images"].shape[-2:]
        tK, tw2c = batch["target_K"], batch["target_w2c"]
        T = tK.shape[1]
        step = target_chunk or T
        parts = [out.gaussians.render(tK[:, i:i + step], tw2c[:, i:i + step], W, H,
                                      min_opacity=cfg.min_opacity)
                 for i in range(0, T, step)]
        render = {k: torch.cat([p[k] for p in parts], 1) for k in parts[0]}
        feats = render["features"]                                       # [B,T,F,H,W] fp32
        h, w = H // cfg.patch_size, W // cfg.patch_size
        B = feats.shape[0]
        pooled = F.adaptive_avg_pool2d(feats.flatten(0, 1), (h, w)).reshape(B, T, -1, h, w)
        head = m.semantic_head
        dino_pred = head.to_dino(pooled.movedim(2, -1)).movedim(-1, 2)
        logits = head.classifier(feats.movedim(2, -1)).movedim(-1, 2)
        dino_target = None
        if self.with_dino_target and m.dino is not None:
            dino_target = m.encode_dino(batch["target_images"], (h, w))
        return {"render": render, "logits": logits, "dino_pred": dino_pred,
                "dino_target": dino_target, "output": out}


def cosine_distance(pred: torch.Tensor, target: torch.Tensor, dim: int = 2) -> torch.Tensor:
    return 1 - F.cosine_similarity(pred.float(), target.float(), dim=dim, eps=1e-6)


def coverage_weighted_distance(pred: torch.Tensor, target: torch.Tensor,
                               alpha: torch.Tensor) -> torch.Tensor:
    """sum_t c_t (1 - cos(pred_t, target_t)) / sum_t c_t over tokens t of pred/target
    [B,T,D,h,w], c_t = ``alpha`` [B,T,1,H,W] (ground-truth mask) averaged over the token's area.
    0 (still connected to pred) when no token is covered."""
    B, T, _, h, w = pred.shape
    cov = F.adaptive_avg_pool2d(alpha.flatten(0, 1).float(), (h, w)).reshape(B, T, h, w)
    dist = cosine_distance(pred, target)                                  # [B,T,h,w]
    return (cov * dist).sum() / cov.sum().clamp_min(1e-6)


class Objective:
    """Weighted loss terms from :class:`RenderForward` outputs and a batch."""

    def __init__(self, loss_cfg, lpips: nn.Module | None = None):
        self.cfg = loss_cfg
        self.lpips = lpips

    def __call__(self, pred: dict, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        c = self.cfg
        r = pred["render"]
        rgb, alpha = r["rgb"].float(), r["alpha"].float()
        gt, gt_alpha = batch["target_images"].float(), batch["target_alpha"].float()
        terms: dict[str, torch.Tensor] = {}
        terms["mse"] = F.mse_loss(rgb, gt)
        terms["mask"] = F.mse_loss(alpha, gt_alpha)
        if self.lpips is not None and c.lpips > 0:
            terms["lpips"] = self.lpips(ensure_min_size(rgb), ensure_min_size(gt)).mean()
        zero = 0.0 * (pred["dino_pred"].float().mean() + pred["logits"].float().mean())
        if pred["dino_target"] is not None:
            terms["dist"] = coverage_weighted_distance(pred["dino_pred"], pred["dino_target"],
                                                       gt_alpha)
        labels = batch["target_labels"]
        n_lab = (labels != IGNORE).sum()
        if n_lab > 0:
            logits = pred["logits"].float().movedim(2, -1).reshape(-1, pred["logits"].shape[2])
            terms["seg"] = F.cross_entropy(logits, labels.reshape(-1), ignore_index=IGNORE)
        weights = {"mse": c.mse, "mask": c.mask, "lpips": c.lpips, "dist": c.dist, "seg": c.seg}
        total = zero
        for k, v in terms.items():
            total = total + weights[k] * v
        terms = {k: v.detach() for k, v in terms.items()}
        terms["labelled_px"] = n_lab.detach().float()
        return total, terms
