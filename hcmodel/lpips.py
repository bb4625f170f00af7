"""VGG16-LPIPS (Zhang et al. 2018, v0.1) in pure torch: no torchvision, no ``lpips`` import.

Weights come from two local files, exactly as the reference implementation uses them:
  * torchvision's ImageNet VGG16 ``vgg16-397923af.pth`` (keys ``features.N.weight|bias``);
    looked up at ``loss.lpips_vgg_weights``, env ``HC_LPIPS_VGG``, then
    ``$TORCH_HOME/hub/checkpoints`` (default ``~/.cache/torch/hub/checkpoints``);
  * the lpips package's linear heads ``weights/v0.1/vgg.pth`` (keys ``lin{k}.model.1.weight``,
    shape [1,C,1,1]); looked up at ``loss.lpips_lin_weights``, env ``HC_LPIPS_LIN``, then inside
    an installed ``lpips`` package (found on disk without importing it: it imports torchvision).
distance(x, y) for RGB in [0, 1]: scale to [-1, 1], shift/scale layer, VGG relu1_2..relu5_3,
unit-normalise channels, squared difference, 1x1 linear head, spatial mean, sum over layers.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

VGG_FILE = "vgg16-397923af.pth"
VGG_URL = "https://download.pytorch.org/models/vgg16-397923af.pth"
# torchvision vgg16 "features" conv layer indices; the taps are the ReLUs after 1_2, 2_2, 3_3,
# 4_3, 5_3 (features[0:4], [4:9], [9:16], [16:23], [23:30] in the lpips package).
_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
_TAPS = (3, 8, 15, 22, 29)
CHANNELS = (64, 128, 256, 512, 512)
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)


class LpipsWeightsMissing(FileNotFoundError):
    pass


def _torch_home() -> Path:
    return Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch"))


def find_vgg_weights(path: str | None = None) -> Path | None:
    for p in (path, os.environ.get("HC_LPIPS_VGG"), _torch_home() / "hub" / "checkpoints" / VGG_FILE):
        if p and Path(p).is_file():
            return Path(p)
    return None


def find_lin_weights(path: str | None = None) -> Path | None:
    for p in (path, os.environ.get("HC_LPIPS_LIN")):
        if p and Path(p).is_file():
            return Path(p)
    try:
        spec = importlib.util.find_spec("lpips")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        p = Path(spec.origin).parent / "weights" / "v0.1" / "vgg.pth"
        if p.is_file():
            return p
    return None


def missing_message(vgg: Path | None, lin: Path | None) -> str:
    need = []
    if vgg is None:
        need.append(f"torchvision VGG16 weights ({VGG_FILE}, from {VGG_URL}): set "
                    f"loss.lpips_vgg_weights or HC_LPIPS_VGG, or put it in "
                    f"{_torch_home() / 'hub' / 'checkpoints'}")
    if lin is None:
        need.append("LPIPS v0.1 linear heads (vgg.pth from the lpips package's weights/v0.1/): "
                    "set loss.lpips_lin_weights or HC_LPIPS_LIN, or pip install lpips")
    return "LPIPS weights not found: " + "; ".join(need)


class VGG16Features(nn.Module):
    """torchvision's vgg16().features layout (same indices, so its state dict loads as is)."""

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        c = 3
        for v in _CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=False)]
                c = v
        self.features = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                out.append(x)
                if len(out) == len(_TAPS):
                    break
        return out


class LPIPS(nn.Module):
    """Frozen LPIPS-VGG distance. ``forward(x, y)`` on RGB [..., 3, H, W] in [0, 1] -> [...]."""

    def __init__(self):
        super().__init__()
        self.net = VGG16Features()
        self.lins = nn.ModuleList([nn.Conv2d(c, 1, 1, bias=False) for c in CHANNELS])
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):
        return super().train(False)   # always eval (no dropout / batch statistics anyway)

    @classmethod
    def from_files(cls, vgg_path: str | os.PathLike, lin_path: str | os.PathLike) -> "LPIPS":
        m = cls()
        vgg = torch.load(vgg_path, map_location="cpu", weights_only=True)
        feats = {k[len("features."):]: v for k, v in vgg.items() if k.startswith("features.")}
        if not feats:
            raise ValueError(f"{vgg_path}: no 'features.*' keys (not a torchvision vgg16 state dict)")
        m.net.features.load_state_dict(feats, strict=True)
        lin = torch.load(lin_path, map_location="cpu", weights_only=True)
        m.lins.load_state_dict({f"{k}.weight": lin[f"lin{k}.model.1.weight"] for k in range(5)})
        return m

    @classmethod
    def random(cls, seed: int = 0) -> "LPIPS":
        """Random VGG (He init) and positive random heads; tests only."""
        m = cls()
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for mod in m.net.features:
                if isinstance(mod, nn.Conv2d):
                    fan_in = mod.weight[0].numel()
                    mod.weight.copy_(torch.randn(mod.weight.shape, generator=g) * (2 / fan_in) ** 0.5)
                    mod.bias.zero_()
            for lin in m.lins:
                lin.weight.copy_(torch.rand(lin.weight.shape, generator=g) / lin.weight.shape[1])
        return m

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:]).float()
        y = y.reshape(-1, *y.shape[-3:]).float()
        n = x.shape[0]
        both = torch.cat([x, y]) * 2 - 1
        both = (both - self.shift) / self.scale
        total = torch.zeros(n, device=x.device)
        for feat, lin in zip(self.net(both), self.lins):
            f = feat / (feat.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d = (f[:n] - f[n:]).pow(2)
            total = total + lin(d).mean(dim=(1, 2, 3))
        return total.reshape(lead)


def load_lpips(vgg_path: str | None = None, lin_path: str | None = None,
               random_init: bool = False) -> LPIPS:
    """LPIPS from local files (see module docstring); raises LpipsWeightsMissing with the fix."""
    if random_init:
        return LPIPS.random()
    vgg, lin = find_vgg_weights(vgg_path), find_lin_weights(lin_path)
    if vgg is None or lin is None:
        raise LpipsWeightsMissing(missing_message(vgg, lin))
    return LPIPS.from_files(vgg, lin)


def lpips_from_config(loss_cfg, log=print) -> LPIPS | None:
    """The LPIPS a config asks for (``loss.lpips > 0``), or None.

    Missing weights: ``loss.lpips_missing == "error"`` raises; ``"warn"`` prints the reason via
    ``log`` and returns None (the caller records the term as disabled).
    """
    if loss_cfg.lpips <= 0:
        return None
    try:
        return load_lpips(loss_cfg.lpips_vgg_weights, loss_cfg.lpips_lin_weights,
                          random_init=loss_cfg.lpips_random_init)
    except LpipsWeightsMissing as e:
        if loss_cfg.lpips_missing == "error":
            raise
        log(f"WARNING: loss.lpips={loss_cfg.lpips} but {e}. The LPIPS term and metric are OFF "
            f"for this run (set loss.lpips_missing=error to make this fatal, loss.lpips=0 to "
            f"silence it).")
        return None


def ensure_min_size(x: torch.Tensor, min_side: int = 32) -> torch.Tensor:
    """VGG needs >= 32 px per side (five 2x pools); upsample tiny images bilinearly."""
    if min(x.shape[-2:]) >= min_side:
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]), size=(max(min_side, x.shape[-2]),
                      max(min_side, x.shape[-1])), mode="bilinear", align_corners=False)
    return y.reshape(*lead, *y.shape[-3:])
