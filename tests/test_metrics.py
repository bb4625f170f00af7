"""Metrics against hand computations; the pure-torch LPIPS with random weights."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hcmodel.metrics import (MetricAccumulator, confusion_matrix, majority_baseline, psnr,
                             segmentation_scores, ssim)


def test_psnr_by_hand():
    a = torch.zeros(1, 3, 4, 4)
    b = torch.full((1, 3, 4, 4), 0.1)          # MSE = 0.01 -> 20 dB
    assert psnr(a, b).item() == pytest.approx(20.0, abs=1e-4)
    c = a.clone()
    c[0, 0, 0, 0] = 1.0                       # MSE = 1 / 48 -> 10 log10(48)
    assert psnr(c, a).item() == pytest.approx(10 * math.log10(48), abs=1e-4)
    both = psnr(torch.stack([b[0], c[0]]), torch.zeros(2, 3, 4, 4))
    assert both.shape == (2,) and both[1].item() == pytest.approx(10 * math.log10(48), abs=1e-4)


def test_ssim_constant_images_by_hand():
    # constant x=a, y=b: sigma terms vanish, SSIM = (2ab + C1) / (a² + b² + C1)
    a, b = 0.3, 0.7
    c1 = 0.01 ** 2
    x, y = torch.full((1, 3, 16, 16), a), torch.full((1, 3, 16, 16), b)
    assert ssim(x, y).item() == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-5)
    r = torch.rand(2, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ssim(r, r), torch.ones(2))


def _ssim_bruteforce(x: np.ndarray, y: np.ndarray, win=11, sigma=1.5) -> float:
    """Per window loops, straight from Wang et al. (2004), Gaussian weights."""
    g = np.exp(-((np.arange(win) - (win - 1) / 2) ** 2) / (2 * sigma ** 2))
    w = np.outer(g, g)
    w /= w.sum()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for ch in range(x.shape[0]):
        for i in range(x.shape[1] - win + 1):
            for j in range(x.shape[2] - win + 1):
                px, py = x[ch, i:i + win, j:j + win], y[ch, i:i + win, j:j + win]
                mx, my = (w * px).sum(), (w * py).sum()
                vx, vy = (w * (px - mx) ** 2).sum(), (w * (py - my) ** 2).sum()
                cov = (w * (px - mx) * (py - my)).sum()
                vals.append((2 * mx * my + c1) * (2 * cov + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2)))
    return float(np.mean(vals))


def test_ssim_matches_bruteforce():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 2, 14, 15, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.randn(x.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    ref = _ssim_bruteforce(x[0].numpy(), y[0].numpy())
    assert ssim(x, y).item() == pytest.approx(ref, abs=1e-6)
    assert 0 < ref < 0.99


def test_miou_and_accuracy_by_hand():
    gt = torch.tensor([[0, 0, 1, 1], [2, 2, 255, 0]])
    pr = torch.tensor([[0, 1, 1, 1], [2, 0, 2, 0]])
    conf = confusion_matrix(pr, gt, 4)
    # labelled pixels: 7; correct: (0,0) (0,2) (0,3) (1,0) (1,3) -> 5
    # class 0: TP 2, FP 1 (gt 2 -> 0), FN 1 (gt 0 -> 1)  -> 2/4
    # class 1: TP 2, FP 1, FN 0 -> 2/3 ; class 2: TP 1, FP 0, FN 1 -> 1/2 ; class 3 absent
    s = segmentation_scores(conf)
    assert s["acc"] == pytest.approx(5 / 7)
    assert s["miou"] == pytest.approx((0.5 + 2 / 3 + 0.5) / 3)
    assert math.isnan(s["iou"][3])
    # majority class 0 everywhere: IoU_0 = 3/7, classes 1 and 2 get 0 -> mIoU 1/7, Acc 3/7
    base = majority_baseline(conf, 0)
    assert base["miou"] == pytest.approx((3 / 7) / 3) and base["acc"] == pytest.approx(3 / 7)
    # mean class accuracy over GT classes 0, 1, 2: 2/3, 2/2, 1/2; foreground (GT != 0): 3 of 4
    assert s["macc"] == pytest.approx((2 / 3 + 1 + 0.5) / 3)
    assert s["acc_fg"] == pytest.approx(3 / 4)
    assert base["macc"] == pytest.approx(1 / 3) and base["acc_fg"] == 0.0


def test_eval_table_names_each_accuracy():
    from hcmodel.evaluate import format_table
    t = format_table({"r": {"psnr": 20.0, "ssim": 0.9, "lpips": math.nan, "miou": 0.5,
                            "macc": 0.61, "acc": 0.82, "acc_fg": 0.43}}).splitlines()
    head = [c.strip() for c in t[0].split("|")[1:-1]]
    row = [c.strip() for c in t[2].split("|")[1:-1]]
    cols = dict(zip(head, row))
    assert cols["mAcc (class mean) ↑"] == "0.610" and cols["pixel Acc (all) ↑"] == "0.820"
    assert cols["pixel Acc (foreground) ↑"] == "0.430" and cols["LPIPS ↓"] == "n/a"


def test_accumulator_averages_per_image():
    acc = MetricAccumulator(3)
    z = torch.zeros(1, 3, 8, 8)
    acc.add_images(torch.full((1, 3, 8, 8), 0.1), z)    # 20 dB
    acc.add_images(torch.full((1, 3, 8, 8), 0.01), z)   # 40 dB
    acc.add_segmentation(torch.tensor([[0, 1]]), torch.tensor([[0, 1]]))
    r = acc.result()
    assert r["psnr"] == pytest.approx(30.0, abs=1e-3) and r["n_images"] == 2
    assert r["miou"] == 1.0 and r["acc"] == 1.0 and math.isnan(r["lpips"])


# ------------------------------------------------------------------------------------------ LPIPS
def _lpips_reference(vgg_sd, lin_sd, x, y):
    """Independent re-statement of LPIPS v0.1: explicit conv stack by index, no nn.Modules."""
    convs = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    pools = {4, 9, 16, 23}
    taps = {3: 0, 8: 1, 15: 2, 22: 3, 29: 4}
    shift = torch.tensor([-.030, -.088, -.188]).view(1, 3, 1, 1)
    scale = torch.tensor([.458, .448, .450]).view(1, 3, 1, 1)

    def feats(t):
        t = ((t * 2 - 1) - shift) / scale
        out = []
        for i in range(30):
            if i in convs:
                t = F.conv2d(t, vgg_sd[f"features.{i}.weight"], vgg_sd[f"features.{i}.bias"], padding=1)
            elif i in pools:
                t = F.max_pool2d(t, 2)
            else:
                t = F.relu(t)
            if i in taps:
                out.append(t)
        return out

    total = 0
    for k, (a, b) in enumerate(zip(feats(x), feats(y))):
        a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
        b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
        total = total + F.conv2d((a - b) ** 2, lin_sd[f"lin{k}.model.1.weight"]).mean(dim=(1, 2, 3))
    return total


def test_lpips_loads_reference_files_and_matches(tmp_path):
    from hcmodel.lpips import LPIPS, load_lpips
    rnd = LPIPS.random(seed=3)
    # write the two files in the layouts torchvision / the lpips package use
    vgg_sd = {f"features.{k}": v for k, v in rnd.net.features.state_dict().items()}
    vgg_sd["classifier.0.weight"] = torch.zeros(2, 2)        # extra keys are ignored
    lin_sd = {f"lin{k}.model.1.weight": lin.weight.clone() for k, lin in enumerate(rnd.lins)}
    torch.save(vgg_sd, tmp_path / "vgg16-397923af.pth")
    torch.save(lin_sd, tmp_path / "vgg.pth")
    m = load_lpips(str(tmp_path / "vgg16-397923af.pth"), str(tmp_path / "vgg.pth"))
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 40, 36, generator=g)
    y = (x + 0.3 * torch.randn(x.shape, generator=g)).clamp(0, 1)
    d = m(x, y)
    torch.testing.assert_close(d, _lpips_reference(vgg_sd, lin_sd, x, y), rtol=1e-4, atol=1e-6)
    assert (d > 0).all()
    torch.testing.assert_close(m(x, x), torch.zeros(2), atol=1e-7, rtol=0)
    # more noise -> larger distance; gradients flow to the image, never to the weights
    y2 = (x + 0.6 * torch.randn(x.shape, generator=g)).clamp(0, 1)
    assert (m(x, y2) > d).all()
    xr = x.clone().requires_grad_(True)
    m(xr, y).sum().backward()
    assert xr.grad.abs().sum() > 0 and all(p.grad is None for p in m.parameters())


def test_lpips_missing_weights_is_loud(tmp_path, monkeypatch):
    from hcmodel.config import tiny_config
    from hcmodel.lpips import LpipsWeightsMissing, lpips_from_config
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("HC_LPIPS_VGG", raising=False)
    monkeypatch.delenv("HC_LPIPS_LIN", raising=False)
    cfg = tiny_config(["loss.lpips=0.1", f"loss.lpips_vgg_weights={tmp_path}/nope.pth"])
    msgs = []
    assert lpips_from_config(cfg.loss, log=msgs.append) is None
    assert len(msgs) == 1 and "LPIPS" in msgs[0] and "OFF" in msgs[0] and "vgg16-397923af.pth" in msgs[0]
    cfg.loss.lpips_missing = "error"
    with pytest.raises(LpipsWeightsMissing, match="HC_LPIPS_VGG"):
        lpips_from_config(cfg.loss, log=msgs.append)
    cfg.loss.lpips = 0.0                       # not asked for: nothing to say
    assert lpips_from_config(cfg.loss, log=msgs.append) is None and len(msgs) == 1
