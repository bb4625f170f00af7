"""A small, dependency-free DINOv2 ViT-S/14 with 4 registers that loads the official weights.

Loads Meta's ``dinov2_vits14_reg4_pretrain.pth`` key layout (cls_token, register_tokens,
pos_embed, patch_embed.proj, blocks.N.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,
mlp.fc2,ls2.gamma}, norm) and the Hugging Face ``Dinov2WithRegistersModel`` names (mapped).
Image sides must be multiples of 14; the 37x37 pretraining position grid is resized bicubically
(Meta's rule, scale factor (n + 0.1) / 37) for other token grids.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OFFICIAL_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_reg4_pretrain.pth"


class DinoWeightsMissing(FileNotFoundError):
    pass


def missing_weights_error(path, field: str = "model.dino_weights") -> DinoWeightsMissing:
    where = f"'{path}' does not exist" if path else "no path is set"
    return DinoWeightsMissing(
        f"DINOv2 ViT-S/14-reg4 weights are needed but {where}. Set config field `{field}` "
        f"(or env HC_DINO_WEIGHTS) to a local dinov2_vits14_reg4_pretrain.pth, downloaded once "
        f"from {OFFICIAL_URL} (or a Hugging Face facebook/dinov2-with-registers-small "
        f"model.safetensors). For tests only, set model.dino_random_init=true; for the "
        f"'w/o DINOv2' ablation, model.use_dino=false.")


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        B, N, D = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, D))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x):
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = _LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, patch)


class DinoV2(nn.Module):
    """ViT with registers, DINOv2 layout. Defaults = ViT-S/14, 4 registers, 518 px grid (37x37)."""

    def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, patch: int = 14,
                 registers: int = 4, mlp_ratio: float = 4.0, pretrain_grid: int = 37):
        super().__init__()
        self.patch = patch
        self.dim = dim
        self.num_registers = registers
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, registers, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))   # unused at inference, kept for keys
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pretrain_grid ** 2, dim))
        self.patch_embed = _PatchEmbed(patch, dim)
        self.blocks = nn.ModuleList([_Block(dim, heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def random_init_(self, seed: int = 0) -> "DinoV2":
        """Deterministic random weights of the right architecture (tests only)."""
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, p in self.named_parameters():
                if name.endswith("gamma"):
                    p.copy_(0.1 + 0.05 * torch.rand(p.shape, generator=g))
                elif "norm" in name and name.endswith("weight"):
                    p.fill_(1.0)
                elif p.dim() >= 2 or name in ("cls_token", "register_tokens", "pos_embed"):
                    p.copy_(0.02 * torch.randn(p.shape, generator=g))
                else:
                    p.zero_()
        return self

    def interpolate_pos_encoding(self, rows: int, cols: int) -> torch.Tensor:
        pos = self.pos_embed
        n = pos.shape[1] - 1
        m = int(math.isqrt(n))
        if rows == m and cols == m:
            return pos
        patch_pos = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos.float(), mode="bicubic", align_corners=False,
                                  scale_factor=((rows + 0.1) / m, (cols + 0.1) / m))
        assert patch_pos.shape[-2:] == (rows, cols)
        patch_pos = patch_pos.to(pos.dtype).permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat([pos[:, :1], patch_pos], dim=1)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised-RGB images [B,3,H,W] (sides multiples of 14) -> final-norm tokens [B,1+R+hw,D]."""
        B, _, H, W = x.shape
        if H % self.patch or W % self.patch:
            raise ValueError(f"DINOv2 input sides must be multiples of {self.patch}, got {H}x{W}")
        rows, cols = H // self.patch, W // self.patch
        tok = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        tok = torch.cat([self.cls_token.expand(B, -1, -1), tok], 1)
        tok = tok + self.interpolate_pos_encoding(rows, cols)
        tok = torch.cat([tok[:, :1], self.register_tokens.expand(B, -1, -1), tok[:, 1:]], 1)
        for blk in self.blocks:
            tok = blk(tok)
        return self.norm(tok)

    def forward(self, images: torch.Tensor, grid: tuple[int, int] | None = None) -> torch.Tensor:
        """RGB in [0,1] [B,3,H,W] -> patch features [B, D, rows, cols].

        With ``grid=(h, w)`` the image is resized (bilinear, antialiased) to (14h, 14w) first so
        the token map is exactly h x w; otherwise sides must already be multiples of 14.
        """
        if grid is not None:
            size = (grid[0] * self.patch, grid[1] * self.patch)
            if tuple(images.shape[-2:]) != size:
                images = F.interpolate(images, size=size, mode="bilinear", align_corners=False,
                                       antialias=True)
        x = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
        tokens = self.forward_tokens(x)[:, 1 + self.num_registers:]
        rows, cols = x.shape[-2] // self.patch, x.shape[-1] // self.patch
        return tokens.transpose(1, 2).reshape(x.shape[0], self.dim, rows, cols)


_HF_RULES = [
    (r"^embeddings\.cls_token$", "cls_token"),
    (r"^embeddings\.mask_token$", "mask_token"),
    (r"^embeddings\.register_tokens$", "register_tokens"),
    (r"^embeddings\.position_embeddings$", "pos_embed"),
    (r"^embeddings\.patch_embeddings\.projection\.(weight|bias)$", r"patch_embed.proj.\1"),
    (r"^encoder\.layer\.(\d+)\.norm([12])\.(weight|bias)$", r"blocks.\1.norm\2.\3"),
    (r"^encoder\.layer\.(\d+)\.attention\.output\.dense\.(weight|bias)$", r"blocks.\1.attn.proj.\2"),
    (r"^encoder\.layer\.(\d+)\.layer_scale([12])\.lambda1$", r"blocks.\1.ls\2.gamma"),
    (r"^encoder\.layer\.(\d+)\.mlp\.(fc[12])\.(weight|bias)$", r"blocks.\1.mlp.\2.\3"),
    (r"^layernorm\.(weight|bias)$", r"norm.\1"),
]
_HF_QKV = re.compile(r"^encoder\.layer\.(\d+)\.attention\.attention\.(query|key|value)\.(weight|bias)$")


def convert_hf_state_dict(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Hugging Face Dinov2WithRegisters names -> Meta names (q, k, v fused into qkv)."""
    out, qkv = {}, {}
    for key, val in sd.items():
        key = re.sub(r"^(dinov2_with_registers|dinov2|model)\.", "", key)
        m = _HF_QKV.match(key)
        if m:
            qkv.setdefault((m.group(1), m.group(3)), {})[m.group(2)] = val
            continue
        for pattern, repl in _HF_RULES:
            if re.match(pattern, key):
                out[re.sub(pattern, repl, key)] = val
                break
    for (layer, kind), parts in qkv.items():
        out[f"blocks.{layer}.attn.qkv.{kind}"] = torch.cat([parts["query"], parts["key"], parts["value"]])
    return out


def load_state_dict_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        sd = load_file(str(path))
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
            sd = sd["model"]
    if any(k.startswith(("embeddings.", "encoder.layer.")) or ".embeddings." in k for k in sd):
        sd = convert_hf_state_dict(sd)
    return sd


def load_dinov2(path: str | os.PathLike | None, random_init: bool = False,
                field: str = "model.dino_weights") -> DinoV2:
    """Frozen, eval-mode DinoV2 from ``path`` (Meta .pth or HF safetensors/bin), or random weights
    when ``random_init`` is set explicitly. Raises DinoWeightsMissing otherwise."""
    model = DinoV2()
    if random_init:
        model.random_init_()
    else:
        if not path or not Path(path).is_file():
            raise missing_weights_error(path, field)
        sd = load_state_dict_file(path)
        missing, unexpected = model.load_state_dict(sd, strict=False)
        missing = [k for k in missing if k != "mask_token"]
        if missing or unexpected:
            raise ValueError(f"{path}: not a DINOv2 ViT-S/14-reg4 state dict "
                             f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    model.requires_grad_(False)
    return model.eval()
