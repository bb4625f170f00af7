"""Evaluation metrics of the paper's tables: PSNR, SSIM, LPIPS (novel views), mIoU, accuracies.

Images are RGB [..., 3, H, W] in [0, 1]; metrics are per image, averaged by the caller
(:class:`MetricAccumulator`). Segmentation uses a confusion matrix accumulated over all pixels
of all evaluated views (labels 255 ignored): IoU_c = TP / (TP + FP + FN) over classes present in
the ground truth or the prediction, mIoU = their mean (Background included, as in Sapiens'
28-class protocol). Three accuracies, because they differ a lot here (Background alone is ~70 %
of the labelled pixels): ``acc`` = correct / labelled pixels (overall pixel accuracy),
``macc`` = mean over classes present in the ground truth of correct_c / pixels_c (the
"mAcc" of segmentation papers), ``acc_fg`` = pixel accuracy over non-Background pixels.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

IGNORE = 255
BACKGROUND = 0   # Sapiens class 0 (hcdata/classes.py)


def psnr(pred: torch.Tensor, target: torch.Tensor, max_val: float = 1.0) -> torch.Tensor:
    """Per-image PSNR [...] in dB: 10 log10(max² / MSE) over C, H, W."""
    mse = (pred.float() - target.float()).pow(2).flatten(-3).mean(-1)
    return 10 * torch.log10(max_val ** 2 / mse.clamp_min(1e-12))


def _gauss_window(size: int, sigma: float, device, dtype) -> torch.Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim(pred: torch.Tensor, target: torch.Tensor, window: int = 11, sigma: float = 1.5,
         max_val: float = 1.0, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Per-image SSIM [...] (Wang et al. 2004): 11x11 Gaussian window, sigma 1.5, 'valid' windows,
    mean over channels and window positions. Images smaller than the window use a window of
    their size."""
    # float64: E[x²] - E[x]² cancels badly in float32 (1e-4 SSIM error on flat regions)
    x = pred.double().reshape(-1, *pred.shape[-3:])
    y = target.double().reshape(-1, *target.shape[-3:])
    n, c, h, w = x.shape
    win = min(window, h, w)
    g = _gauss_window(win, sigma, x.device, x.dtype)
    kern = (g[:, None] * g[None, :]).expand(c, 1, win, win)

    def filt(t):
        return F.conv2d(t, kern, groups=c)

    c1, c2 = (k1 * max_val) ** 2, (k2 * max_val) ** 2
    mx, my = filt(x), filt(y)
    sxx = filt(x * x) - mx * mx
    syy = filt(y * y) - my * my
    sxy = filt(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.flatten(1).mean(1).reshape(pred.shape[:-3]).to(torch.float32)


def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, num_classes: int,
                     ignore_index: int = IGNORE) -> torch.Tensor:
    """[num_classes, num_classes] int64 counts, rows = ground truth, columns = prediction."""
    t = target.reshape(-1).long()
    p = pred.reshape(-1).long()
    keep = t != ignore_index
    t, p = t[keep], p[keep].clamp(0, num_classes - 1)
    return torch.bincount(t * num_classes + p, minlength=num_classes ** 2).reshape(num_classes, num_classes)


def segmentation_scores(conf: torch.Tensor) -> dict[str, float]:
    """From a confusion matrix (rows GT): mIoU (over classes present in GT or prediction),
    pixel accuracy ``acc``, mean class accuracy ``macc`` (classes present in GT), foreground
    pixel accuracy ``acc_fg`` (GT not Background), per-class IoU (NaN where absent)."""
    conf = conf.double()
    tp = conf.diag()
    gt = conf.sum(1)
    union = conf.sum(0) + gt - tp
    present = union > 0
    iou = torch.where(present, tp / union.clamp_min(1), torch.full_like(tp, math.nan))
    total = conf.sum()
    in_gt = gt > 0
    fg = torch.arange(len(gt)) != BACKGROUND
    fg_total = gt[fg].sum()
    return {"miou": float(iou[present].mean()) if present.any() else math.nan,
            "acc": float(tp.sum() / total) if total > 0 else math.nan,
            "macc": float((tp[in_gt] / gt[in_gt]).mean()) if in_gt.any() else math.nan,
            "acc_fg": float(tp[fg].sum() / fg_total) if fg_total > 0 else math.nan,
            "iou": iou.tolist()}


def majority_baseline(conf: torch.Tensor, majority: int) -> dict[str, float]:
    """Scores of predicting class ``majority`` everywhere, from a confusion matrix's GT counts."""
    gt = conf.sum(1)
    base = torch.zeros_like(conf)
    base[:, majority] = gt
    return segmentation_scores(base)


class MetricAccumulator:
    """Running means of per-image PSNR / SSIM / LPIPS and a segmentation confusion matrix."""

    def __init__(self, num_classes: int, lpips=None):
        self.num_classes = num_classes
        self.lpips = lpips
        self.sums: dict[str, float] = {"psnr": 0.0, "ssim": 0.0, "lpips": 0.0}
        self.count = 0
        self.conf = torch.zeros(num_classes, num_classes, dtype=torch.long)

    @torch.no_grad()
    def add_images(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        pred, target = pred.clamp(0, 1).reshape(-1, *pred.shape[-3:]), target.reshape(-1, *target.shape[-3:])
        self.sums["psnr"] += float(psnr(pred, target).sum())
        self.sums["ssim"] += float(ssim(pred, target).sum())
        if self.lpips is not None:
            from .lpips import ensure_min_size
            self.sums["lpips"] += float(self.lpips(ensure_min_size(pred), ensure_min_size(target)).sum())
        self.count += pred.shape[0]

    @torch.no_grad()
    def add_segmentation(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        self.conf += confusion_matrix(pred.cpu(), target.cpu(), self.num_classes)

    def merge_(self, other_sums: dict, other_count: int, other_conf: torch.Tensor) -> None:
        for k in self.sums:
            self.sums[k] += other_sums[k]
        self.count += other_count
        self.conf += other_conf

    def result(self) -> dict[str, float]:
        n = max(self.count, 1)
        out = {"psnr": self.sums["psnr"] / n, "ssim": self.sums["ssim"] / n,
               "lpips": self.sums["lpips"] / n if self.lpips is not None else math.nan,
               "n_images": self.count}
        seg = segmentation_scores(self.conf)
        out.update(miou=seg["miou"], acc=seg["acc"], macc=seg["macc"], acc_fg=seg["acc_fg"],
                   n_label_pixels=int(self.conf.sum()))
        return out
