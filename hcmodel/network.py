"""HumanCrafter: posed images (+ body prior, + Plücker rays) -> pixel-aligned semantic Gaussians.

Data flow for B scenes with V input views of H x W pixels, patch P, grid h = H/P, w = W/P:
  tokens   cat(RGB, body prior, Plücker) -> P x P patchify + linear -> [B, V*h*w, d1]
  DINO f   frozen ViT-S/14-reg4 on the image resized to (14h, 14w): its 14 px token map is
           exactly the h x w reconstruction grid (P=8: 448 px for 256, 896 px for 512)
  blocks   GQA over all views' tokens jointly; with pixel-align on, every block also applies its
           own attention weights softmax(QK^T/sqrt(d_head) + B) to the DINO stream f; B is
           applied inside the attention from a small per-head table (hcmodel.attention)
  decoder  1x1 conv on the token grid -> P*P*C channels -> pixel shuffle -> per-pixel Gaussians
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from .cameras import plucker_embedding
from .config import Config, ModelConfig
from .dinov2 import DinoV2, load_dinov2
from .gaussians import Gaussians, activate, raw_channel_layout
from .layers import Block, RelativePositionBias, RMSNorm


@dataclass
class ModelOutput:
    gaussians: Gaussians
    depth: torch.Tensor          # [B,V,1,H,W] predicted per-pixel depth (camera z)
    offset: torch.Tensor         # [B,V,3,H,W] Delta
    dino_features: torch.Tensor | None   # [B,V,384,h,w] DINO features of the inputs (if used)


class SemanticHead(nn.Module):
    """Maps rendered semantic features [.., F, H, W] to DINO space (for L_dist) and class logits.

    Both maps are linear per pixel. The DINO projection has no bias, so projecting the
    rendered F-dim features equals rendering per-Gaussian 384-d features W f_i (blending is
    linear): cheap to render, yet directly comparable (cosine) with DINO features.
    """

    def __init__(self, feature_dim: int, dino_dim: int, num_classes: int):
        super().__init__()
        self.to_dino = nn.Linear(feature_dim, dino_dim, bias=False)
        self.classifier = nn.Linear(feature_dim, num_classes)

    def forward(self, rendered: torch.Tensor) -> dict[str, torch.Tensor]:
        x = rendered.movedim(-3, -1)
        return {"dino": self.to_dino(x).movedim(-1, -3), "logits": self.classifier(x).movedim(-1, -3)}


class HumanCrafter(nn.Module):
    def __init__(self, cfg: ModelConfig | Config):
        super().__init__()
        cfg = cfg.model if isinstance(cfg, Config) else cfg
        cfg.validate()
        self.cfg = cfg
        P = cfg.patch_size
        in_ch = 3 + cfg.prior_channels + (6 if cfg.camera_embedding else 0)
        self.patch_embed = nn.Conv2d(in_ch, cfg.d_model, P, P)   # == patchify + linear
        # decode_tokens=false with pixel-align decodes f only: the last block's token update
        # and the final norm would feed nothing, so they are not built (DDP then needs no
        # unused-parameter scan)
        self.tokens_decoded = cfg.decode_tokens or not cfg.pixel_align
        self.blocks = nn.ModuleList([
            Block(cfg.d_model, cfg.n_heads, cfg.n_kv_heads, cfg.ffn_ratio, cfg.attention,
                  tokens_out=self.tokens_decoded or i < cfg.n_blocks - 1)
            for i in range(cfg.n_blocks)])
        self.rel_bias = nn.ModuleList([RelativePositionBias(cfg.n_heads, cfg.rel_bias_grid)
                                       for _ in range(cfg.n_blocks)]) if cfg.rel_pos_bias else None
        self.norm = RMSNorm(cfg.d_model) if self.tokens_decoded else None

        self.dino: DinoV2 | None = None
        self.feature_source = None
        if cfg.use_dino:
            self.dino = load_dinov2(cfg.resolve_dino_weights(), random_init=cfg.dino_random_init)
        elif cfg.pixel_align:  # "w/o DINOv2": aggregate learned patch features instead
            self.feature_source = nn.Conv2d(in_ch, cfg.dino_dim, P, P)

        layout = raw_channel_layout(cfg.sh_degree, cfg.feature_dim)
        self.raw_channels = sum(layout.values())
        dec_in = (cfg.dino_dim + (cfg.d_model if cfg.decode_tokens else 0)) if cfg.pixel_align \
            else cfg.d_model
        self.decoder = nn.Conv2d(dec_in, P * P * self.raw_channels, 1)
        self.semantic_head = SemanticHead(cfg.feature_dim, cfg.dino_dim, cfg.num_classes)
        self._init_weights(layout)

    def _init_weights(self, layout):
        for m in self.modules():
            if isinstance(m, nn.Linear) and not (self.dino is not None and
                                                 any(m is d for d in self.dino.modules())):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.decoder.weight, std=1e-3)
        bias = torch.zeros(self.raw_channels)
        start = dict(zip(layout, torch.tensor([0, *layout.values()]).cumsum(0).tolist()))
        bias[start["opacity"]] = -2.0            # start semi-transparent (sigmoid -> 0.12)
        bias[start["quat"]] = 1.0                # identity rotation
        # pixel_shuffle reads each output channel from P² consecutive input channels
        self.decoder.bias.data.copy_(bias.repeat_interleave(self.cfg.patch_size ** 2))

    # -- frozen DINO is neither trained nor checkpointed --------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        if self.dino is not None:
            self.dino.eval()
        return self

    def state_dict(self, *args, **kwargs):
        sd = super().state_dict(*args, **kwargs)
        prefix = kwargs.get("prefix", "")
        return type(sd)((k, v) for k, v in sd.items() if not k.startswith(prefix + "dino."))

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        state_dict = dict(state_dict)
        if self.dino is not None:
            for k, v in self.dino.state_dict().items():
                state_dict.setdefault("dino." + k, v)
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]

    # -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_dino(self, images: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """Frozen DINO features [B,V,384,h,w] of RGB [B,V,3,H,W] in [0,1] (also the L_dist target)."""
        if self.dino is None:
            raise RuntimeError("model.use_dino is false: no DINOv2 encoder in this model")
        B, V = images.shape[:2]
        f = self.dino(images.flatten(0, 1).float(), grid=grid)
        return f.reshape(B, V, *f.shape[1:])

    def forward(self, images: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor,
                body_prior: torch.Tensor | None = None,
                dino_features: torch.Tensor | None = None) -> ModelOutput:
        """images [B,V,3,H,W] RGB in [0,1]; K [B,V,3,3]; w2c [B,V,4,4] (OpenCV, world->camera);
        body_prior [B,V,C,H,W] (normal: 3 ch in [-1,1], depth: 1 ch camera z, coords: 3 ch world
        xyz; 0 where no body) as configured by model.body_prior; dino_features: optional
        precomputed [B,V,384,h,w]. H and W must be multiples of model.patch_size."""
        cfg = self.cfg
        B, V, _, H, W = images.shape
        P = cfg.patch_size
        if H % P or W % P:
            raise ValueError(f"image size {H}x{W} is not a multiple of model.patch_size={P}")
        h, w = H // P, W // P

        inputs = [images * 2 - 1]
        if cfg.prior_channels:
            if body_prior is None or body_prior.shape[2] != cfg.prior_channels:
                raise ValueError(f"model.body_prior={cfg.body_prior!r} needs body_prior "
                                 f"[B,V,{cfg.prior_channels},H,W], got "
                                 f"{None if body_prior is None else tuple(body_prior.shape)}")
            inputs.append(body_prior.to(images.dtype))
        if cfg.camera_embedding:
            inputs.append(plucker_embedding(K.float(), w2c.float(), H, W).to(images.dtype))
        x_img = torch.cat(inputs, dim=2).flatten(0, 1)                     # [BV,C,H,W]
        x = self.patch_embed(x_img).flatten(2).transpose(1, 2)              # [BV,hw,d1]
        x = x.reshape(B, V * h * w, cfg.d_model)

        feats, dino = None, None
        if cfg.pixel_align or cfg.use_dino:
            if cfg.use_dino:
                dino = dino_features if dino_features is not None else self.encode_dino(images, (h, w))
                if cfg.pixel_align:
                    feats = dino.flatten(3).transpose(2, 3).reshape(B, V * h * w, cfg.dino_dim)
                    feats = feats.to(x.dtype)
            else:
                feats = self.feature_source(x_img).flatten(2).transpose(1, 2)
                feats = feats.reshape(B, V * h * w, cfg.dino_dim)

        for i, block in enumerate(self.blocks):
            bias = self.rel_bias[i](V, h, w) if self.rel_bias is not None else None
            if cfg.grad_checkpointing and torch.is_grad_enabled():
                x, feats = checkpoint(block, x, bias, feats, use_reentrant=False)
            else:
                x, feats = block(x, bias, feats)
        if self.norm is not None:
            x = self.norm(x)

        if cfg.pixel_align:
            dec = torch.cat([x, feats], -1) if cfg.decode_tokens else feats
        else:
            dec = x
        dec = dec.reshape(B * V, h, w, -1).permute(0, 3, 1, 2)
        raw = F.pixel_shuffle(self.decoder(dec), P)                          # [BV,C,H,W]
        raw = raw.reshape(B, V, self.raw_channels, H, W)
        gaussians, extras = activate(raw, K, w2c, cfg)
        return ModelOutput(gaussians, extras["depth"], extras["offset"], dino)


def build_model(cfg: Config | ModelConfig) -> HumanCrafter:
    return HumanCrafter(cfg)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Trainable, frozen (DINO) and total parameter counts."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return {"trainable": trainable, "frozen": frozen, "total": trainable + frozen}
