"""Per-pixel Gaussian parameters: raw decoder channels -> activated, pixel-aligned 3D Gaussians."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from .cameras import unproject_depth
from .render import rasterize
from .render.sh import SH_C0, num_sh_bases


@dataclass
class Gaussians:
    """B scenes of N Gaussians. quats are unit (w, x, y, z); sh [B,N,(deg+1)^2,3]."""
    means: torch.Tensor       # [B,N,3] world
    quats: torch.Tensor       # [B,N,4]
    scales: torch.Tensor      # [B,N,3]
    opacities: torch.Tensor   # [B,N]
    sh: torch.Tensor          # [B,N,K,3]
    features: torch.Tensor    # [B,N,F] semantic features

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[-2] ** 0.5)) - 1

    def render(self, K, w2c, width: int, height: int, **kw) -> dict[str, torch.Tensor]:
        """hcmodel.render.rasterize on these Gaussians (features included). Runs in fp32."""
        with torch.autocast(device_type=self.means.device.type, enabled=False):
            return rasterize(self.means.float(), self.quats.float(), self.scales.float(),
                             self.opacities.float(), self.sh.float(), K.float(), w2c.float(),
                             width, height, features=self.features.float(),
                             sh_degree=self.sh_degree, **kw)


def raw_channel_layout(sh_degree: int, feature_dim: int) -> dict[str, int]:
    """Decoder output channels per pixel, in order."""
    return {"depth": 1, "offset": 3, "opacity": 1, "scale": 3, "quat": 4,
            "sh": 3 * num_sh_bases(sh_degree), "features": feature_dim}


def activate(raw: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor, cfg) -> tuple[Gaussians, dict]:
    """raw [B,V,C,H,W] -> (Gaussians with N = V*H*W, extras{depth [B,V,1,H,W], offset}).

    Activations follow the paper's appendix: sigmoid everywhere except the quaternion
    (L2-normalised); s = s_min sigmoid + s_max (1 - sigmoid); depth and offset are sigmoid
    mapped to [depth_min, depth_max] and [-offset_max, offset_max]; the SH DC term is a sigmoid
    colour in [0,1] converted to SH, higher bands sh_rest_max (2 sigmoid - 1). The semantic
    features stay linear (they are compared by cosine and fed to a linear classifier).
    mu = c2w(K^-1 [u + 0.5, v + 0.5, 1] D) + Delta.
    """
    layout = raw_channel_layout(cfg.sh_degree, cfg.feature_dim)
    parts = dict(zip(layout, raw.split(list(layout.values()), dim=2)))
    B, V, _, H, W = raw.shape
    depth = cfg.depth_min + (cfg.depth_max - cfg.depth_min) * torch.sigmoid(parts["depth"])
    offset = cfg.offset_max * (2 * torch.sigmoid(parts["offset"]) - 1)
    base = unproject_depth(depth[:, :, 0].float(), K.float(), w2c.float())     # [B,V,H,W,3]
    means = base + offset.permute(0, 1, 3, 4, 2).float()

    def flat(t):  # [B,V,C,H,W] -> [B,N,C]
        return t.permute(0, 1, 3, 4, 2).reshape(B, V * H * W, t.shape[2])

    s = torch.sigmoid(flat(parts["scale"]))
    scales = cfg.scale_min * s + cfg.scale_max * (1 - s)
    quats = F.normalize(flat(parts["quat"]), dim=-1, eps=1e-8)
    opac = torch.sigmoid(flat(parts["opacity"]))[..., 0]
    sh_raw = flat(parts["sh"]).reshape(B, V * H * W, -1, 3)
    sh_dc = (torch.sigmoid(sh_raw[:, :, :1]) - 0.5) / SH_C0
    sh_rest = cfg.sh_rest_max * (2 * torch.sigmoid(sh_raw[:, :, 1:]) - 1)
    g = Gaussians(means=means.reshape(B, V * H * W, 3), quats=quats, scales=scales,
                  opacities=opac, sh=torch.cat([sh_dc, sh_rest], dim=2),
                  features=flat(parts["features"]))
    return g, {"depth": depth, "offset": offset}
