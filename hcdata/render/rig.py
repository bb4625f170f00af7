"""The 36-camera three-tier rig: full body, upper body, face (12 azimuths each).

Targets come from body joints when a body is present, from the scan's bounding box otherwise.
Full-body framing follows the paper's "global scale 1.4": for objects in [-0.5, 0.5] the camera
sits at radius 1.4, so for our [-1, 1]^3 scans the nominal radius is 1.4 * 2 = 2.8 at the
39.6° vertical field of view; if a scan would touch the border of any full-body view at that
radius (close body parts appear larger than the centre plane predicts) the whole tier moves back
until every vertex is inside with the configured margin. The upper-body and face tiers are
framed by a half-height (in units of the subject's height) around their target.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from hcdata import geometry
from hcdata.renders import Camera


@dataclass
class TierConfig:
    name: str
    target: str  # joint name: pelvis | chest | head
    fov_deg: float = 39.6
    n_views: int = 12
    elevation_deg: float = 0.0
    azimuth_offset_deg: float = 0.0
    # Full-body tier: radius = global_scale * 2 (scan half-extent 1); others: half-height framing.
    global_scale: float | None = None
    half_height: float | None = None  # fraction of subject height shown above/below the target


@dataclass
class RigConfig:
    width: int = 512
    height: int = 512
    border_margin: float = 0.03  # fraction of the image kept free around full-body views
    tiers: list[TierConfig] = field(default_factory=lambda: [
        TierConfig("full", "pelvis", global_scale=1.4),
        TierConfig("upper", "chest", elevation_deg=10.0, azimuth_offset_deg=15.0, half_height=0.28),
        TierConfig("face", "head", elevation_deg=5.0, half_height=0.09),
    ])

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "RigConfig":
        d = dict(d)
        tiers = [TierConfig(**t) for t in d.pop("tiers", [])] or None
        cfg = cls(**d)
        if tiers is not None:
            cfg.tiers = tiers
        return cfg

    def validate(self) -> None:
        names = [t.name for t in self.tiers]
        if len(set(names)) != len(names):
            raise ValueError(f"rig: duplicate tier names {names}")
        for t in self.tiers:
            if (t.global_scale is None) == (t.half_height is None):
                raise ValueError(f"rig tier {t.name}: set exactly one of global_scale, half_height")
            if t.n_views < 1 or not 1.0 < t.fov_deg < 170.0:
                raise ValueError(f"rig tier {t.name}: bad n_views or fov_deg")


def bbox_joints(vertices: np.ndarray) -> dict[str, np.ndarray]:
    """Joint guesses from a scan alone (no body): fixed fractions of the subject's height, x/z
    from the median of the vertices in that height band (robust to outstretched arms)."""
    lo, hi = vertices.min(0), vertices.max(0)
    h = hi[1] - lo[1]
    out = {}
    for name, frac in (("pelvis", 0.53), ("chest", 0.72), ("neck", 0.84), ("head", 0.93)):
        y = lo[1] + frac * h
        band = vertices[np.abs(vertices[:, 1] - y) < 0.04 * h]
        xz = np.median(band[:, [0, 2]], axis=0) if len(band) else (lo[[0, 2]] + hi[[0, 2]]) / 2
        out[name] = np.array([xz[0], y, xz[1]])
    return out


def _ring(tier: TierConfig, target: np.ndarray, radius: float, K: np.ndarray, w: int, h: int):
    cams = []
    el = np.radians(tier.elevation_deg)
    for i in range(tier.n_views):
        az_deg = (tier.azimuth_offset_deg + 360.0 * i / tier.n_views) % 360.0
        az = np.radians(az_deg)
        # azimuth 0 looks at the subject's front (+z); azimuth grows toward the subject's left (+x).
        offset = radius * np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
        w2c = geometry.look_at(target + offset, target)
        cams.append(Camera(f"{tier.name}_{i:03d}", tier.name, K, w2c, w, h, az_deg, tier.elevation_deg))
    return cams


def fits(cams: list[Camera], pts: np.ndarray, margin_px: float) -> bool:
    for c in cams:
        uv, z = geometry.project(c.K, c.w2c, pts)
        if (z <= 0).any():
            return False
        if (uv.min() < margin_px or uv[:, 0].max() > c.width - margin_px
                or uv[:, 1].max() > c.height - margin_px):
            return False
    return True


def build_cameras(cfg: RigConfig, vertices: np.ndarray,
                  joints: dict[str, np.ndarray] | None = None) -> list[Camera]:
    """Cameras for one normalized scan. ``joints`` (normalized) override the bbox guesses."""
    cfg.validate()
    guess = bbox_joints(vertices)
    if joints:
        guess.update({k: np.asarray(v, float) for k, v in joints.items()})
    subject_h = float(vertices[:, 1].max() - vertices[:, 1].min())
    rng = np.random.default_rng(0)
    sample = vertices if len(vertices) <= 50_000 else vertices[rng.choice(len(vertices), 50_000, replace=False)]
    cams: list[Camera] = []
    for tier in cfg.tiers:
        K = geometry.intrinsics(tier.fov_deg, cfg.width, cfg.height)
        target = guess[tier.target]
        tan = np.tan(np.radians(tier.fov_deg) / 2)
        if tier.global_scale is not None:
            radius = tier.global_scale * 2.0
            margin = cfg.border_margin * max(cfg.width, cfg.height)
            for _ in range(60):
                ring = _ring(tier, target, radius, K, cfg.width, cfg.height)
                if fits(ring, sample, margin):
                    break
                radius *= 1.04
            else:
                raise ValueError(f"rig tier {tier.name}: scan does not fit at radius {radius:.2f}")
        else:
            radius = tier.half_height * subject_h / tan
            ring = _ring(tier, target, radius, K, cfg.width, cfg.height)
        cams.extend(ring)
    return cams
