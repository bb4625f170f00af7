"""One dataclass tree for the whole model/training setup, with YAML I/O and dotted overrides.

    cfg = load_config("cfg.yaml", ["model.n_blocks=2", "train.stages.0.iters=100"])
    cfg = load_config(None, ["preset=tiny"])          # or a top-level ``preset: tiny`` in YAML
    yaml.safe_dump(config_to_dict(cfg))

Defaults are the seed paper's numbers (docs/model.md). Values the paper does not give
(width, depth, patch size of the transformer) are our choices, marked below. To add a section,
add a dataclass and a field on ``Config``; loading, saving and overrides pick it up.
"""
from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

BODY_PRIOR_CHANNELS = {"none": 0, "depth": 1, "coords": 3, "normal": 3}


@dataclass
class ModelConfig:
    # --- input tokens -------------------------------------------------------------------
    body_prior: str = "normal"          # none | depth | coords | normal (paper: SMPL normal render)
    camera_embedding: bool = True       # Plücker ray embedding (6 ch) in the input tokens
    patch_size: int = 8                 # P (not given in the paper; 8 like GS-LRM)
    # --- cross-view transformer (paper: GQA, RMS pre-norm, GELU FFN) -----------------------
    d_model: int = 512                  # d1 (not given in the paper; 39M trainable, see docs)
    n_blocks: int = 12                  # N_f (not given in the paper)
    n_heads: int = 8
    n_kv_heads: int = 2                 # grouped-query attention: kv heads shared by 4 q heads
    ffn_ratio: float = 4.0
    rel_pos_bias: bool = True           # learnable relative position bias B per block
    rel_bias_grid: int = 32             # token-grid side the bias table is stored at (256/P)
    attention: str = "auto"             # auto (flex on CUDA, chunked on CPU) | flex | chunked | dense
    grad_checkpointing: bool = False    # per-block activation checkpointing (train at scale)
    # --- DINOv2 ViT-S/14 with 4 registers (frozen) --------------------------------------
    use_dino: bool = True               # False: ablation "w/o DINOv2" (learned patch features)
    dino_weights: Optional[str] = None  # dinov2_vits14_reg4_pretrain.pth; env HC_DINO_WEIGHTS
    dino_random_init: bool = False      # tests only: random DINO weights, explicitly opted in
    dino_dim: int = 384                 # d2
    # --- pixel-align aggregation ---------------------------------------------------------
    pixel_align: bool = True            # False: ablation "w/o PA", decode transformer tokens
    decode_tokens: bool = True          # also feed the transformer's tokens to the 1x1 decoder
    # --- Gaussian head -------------------------------------------------------------------
    sh_degree: int = 3
    feature_dim: int = 32               # rendered semantic feature channels per Gaussian
    num_classes: int = 28               # Sapiens body-part classes
    scale_min: float = 5e-4
    scale_max: float = 2e-2
    depth_min: float = 0.5              # depth = depth_min + (depth_max - depth_min) sigmoid
    depth_max: float = 5.0
    offset_max: float = 0.1             # |Delta| <= offset_max per axis (2 sigmoid - 1)
    sh_rest_max: float = 0.5            # higher-order SH in [-sh_rest_max, sh_rest_max]
    min_opacity: float = 0.005          # dropped at render time

    def validate(self) -> None:
        if self.body_prior not in BODY_PRIOR_CHANNELS:
            raise ValueError(f"model.body_prior must be one of {list(BODY_PRIOR_CHANNELS)}, "
                             f"got {self.body_prior!r}")
        if self.d_model % self.n_heads:
            raise ValueError("model.d_model must be divisible by model.n_heads")
        if self.n_heads % self.n_kv_heads:
            raise ValueError("model.n_heads must be divisible by model.n_kv_heads")
        if self.pixel_align and self.dino_dim % self.n_heads:
            raise ValueError("model.dino_dim must be divisible by model.n_heads (pixel-align "
                             "splits the DINO features across the attention heads)")
        if self.attention not in ("auto", "flex", "chunked", "dense"):
            raise ValueError(f"model.attention must be auto|flex|chunked|dense, got {self.attention!r}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError("model.sh_degree must be in 0..3")
        if not 0 < self.scale_min < self.scale_max:
            raise ValueError("need 0 < model.scale_min < model.scale_max")

    @property
    def prior_channels(self) -> int:
        return BODY_PRIOR_CHANNELS[self.body_prior]

    def resolve_dino_weights(self) -> Optional[str]:
        return self.dino_weights or os.environ.get("HC_DINO_WEIGHTS") or None


@dataclass
class DataConfig:
    resolution: int = 256               # stage resolution is overridden by train.stages
    k_v: int = 1                        # input views (paper ablates 1 and 2)
    # --- view sampling (docs/training.md) -- added by hcmodel.data --------------------------
    input_tiers: list[str] = field(default_factory=lambda: ["full"])
    input_policy: str = "random"        # random | spread (evenly spaced azimuths, random start)
    target_tiers: list[str] = field(default_factory=lambda: ["full", "upper", "face"])
    num_targets: int = 4                # novel views rendered per sample (L_render, L_dist)
    targets_exclude_inputs: bool = True
    num_label_views: int = 2            # k_s labelled views per sample (CE) when the scan has any
    normal_space: str = "camera"        # body-normal prior fed as camera- or world-space normals
    num_workers: int = 2                # DataLoader workers per process (0 = in-process)
    on_corrupt: str = "stop"            # damaged shard chunk: stop (error naming it) | skip (count, log)
    eval_input_views: list[str] = field(default_factory=lambda: ["full_000", "full_006"])
    eval_view_stride: int = 3           # eval targets: every 3rd view of target_tiers + labelled


@dataclass
class LossConfig:
    mse: float = 1.0
    mask: float = 1.0                   # lambda_m
    lpips: float = 0.1                  # lambda_p
    dist: float = 0.5                   # lambda_dist, 1 - cos(rendered, DINO of the GT view)
    seg: float = 0.5                    # lambda_seg (paper: "lambda_dist and lambda_dist2 = 0.5")
    lpips_missing: str = "warn"         # lpips > 0 but weights absent: warn (term off) | error
    lpips_vgg_weights: Optional[str] = None   # torchvision vgg16-397923af.pth; env HC_LPIPS_VGG
    lpips_lin_weights: Optional[str] = None   # lpips package weights/v0.1/vgg.pth; env HC_LPIPS_LIN
    lpips_random_init: bool = False     # tests only: random VGG + linear heads


@dataclass
class StageConfig:
    iters: int
    resolution: int


@dataclass
class TrainConfig:
    optimizer: str = "adamw"
    lr: float = 4e-4                    # peak
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.05          # not on norm layers / 1-D parameters
    warmup_steps: int = 2000
    schedule: str = "cosine"
    stages: list[StageConfig] = field(default_factory=lambda: [StageConfig(80_000, 256),
                                                               StageConfig(20_000, 512)])
    grad_clip: float = 1.0
    precision: str = "bf16"             # autocast dtype; the rasterizer runs in fp32
    # --- loop (hcmodel.train) -------------------------------------------------------------
    min_lr: float = 0.0                 # cosine floor
    batch_size: int = 8                 # per process
    seed: int = 0
    deterministic: bool = True          # torch.use_deterministic_algorithms (warn_only): the same
                                        # run twice gives the same weights (CPU threads otherwise
                                        # reorder the rasterizer backward's accumulations)
    max_steps: Optional[int] = None     # stop early (schedule still spans all stages)
    log_every: int = 10
    image_every: int = 500              # TensorBoard images (render vs GT vs segmentation)
    val_every: int = 2000
    val_scans: int = 16                 # val scans per periodic validation (0 = all)
    ckpt_every: int = 1000
    keep_ckpts: int = 3
    progress: bool = True               # rich progress bar (rank 0)
    device: str = "auto"                # auto (cuda:LOCAL_RANK if available, else cpu) | cpu | cuda


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> "Config":
        self.model.validate()
        check_ranges(self)
        return self


def check_ranges(cfg: "Config") -> None:
    """Values the types allow but the trainer cannot use: one ValueError naming the key."""
    t, d = cfg.train, cfg.data
    need = [("train.batch_size", t.batch_size >= 1, ">= 1"), ("train.lr", t.lr > 0 and math.isfinite(t.lr), "> 0"),
            ("train.min_lr", 0 <= t.min_lr <= t.lr, "in [0, train.lr]"),
            ("train.warmup_steps", t.warmup_steps >= 0, ">= 0"), ("train.grad_clip", t.grad_clip >= 0, ">= 0"),
            ("train.weight_decay", t.weight_decay >= 0, ">= 0"),
            ("train.betas", all(0 <= b < 1 for b in t.betas), "each in [0, 1)"),
            ("train.stages", bool(t.stages) and all(s.iters >= 1 and s.resolution >= 1 for s in t.stages),
             "non-empty, iters and resolution >= 1"),
            ("train.max_steps", t.max_steps is None or t.max_steps >= 0, ">= 0"),
            ("train.keep_ckpts", t.keep_ckpts >= 0, ">= 0"), ("train.log_every", t.log_every >= 0, ">= 0"),
            ("train.ckpt_every", t.ckpt_every >= 0, ">= 0"), ("train.val_every", t.val_every >= 0, ">= 0"),
            ("train.val_scans", t.val_scans >= 0, ">= 0"), ("data.resolution", d.resolution >= 1, ">= 1"),
            ("data.num_workers", d.num_workers >= 0, ">= 0"),
            ("data.on_corrupt", d.on_corrupt in ("stop", "skip"), "stop or skip")]
    for key, ok, what in need:
        if not ok:
            sec, name = key.split(".")
            value = getattr(getattr(cfg, sec), name)
            raise ValueError(f"config {key} must be {what}, got {value!r}")


# Presets are dotted overrides applied on top of the defaults.
PRESETS: dict[str, list[str]] = {
    "default": [],
    # CPU tests: a few hundred thousand parameters, 2 blocks, tiny random DINO stand-in
    "tiny": ["model.patch_size=4", "model.d_model=32", "model.n_blocks=2", "model.n_heads=4",
             "model.n_kv_heads=2", "model.rel_bias_grid=4", "model.dino_random_init=true",
             "model.feature_dim=8", "model.sh_degree=1", "data.resolution=16",
             "train.stages=[{iters: 4, resolution: 16}]"],
}


def tiny_config(overrides: list[str] = ()) -> Config:
    return load_config(None, ["preset=tiny", *overrides])


# ------------------------------------------------------------------------------------------
# generic (de)serialisation

def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union:                                   # Optional[X]
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if _is_dataclass_type(tp):
        if dataclasses.is_dataclass(value):
            return value
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return _from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a list, got {value!r}")
        if origin is tuple:
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
            if len(value) != len(args):
                raise TypeError(f"{where}: expected {len(args)} items, got {value!r}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        return [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise TypeError(f"{where}: expected true/false, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise TypeError(f"{where}: expected a number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise TypeError(f"{where}: expected an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise TypeError(f"{where}: expected a string, got {value!r}")
    return value


def _from_dict(cls, data: dict, where: str = ""):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise KeyError(f"unknown config key(s) {sorted(unknown)} in section "
                       f"'{where or 'top level'}'; valid: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


def config_to_dict(cfg) -> dict:
    """Plain dict (YAML-safe: tuples become lists) of a Config or any section."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v
    return plain(cfg)


def config_from_dict(data: dict) -> Config:
    return _from_dict(Config, dict(data)).validate()


def _set_dotted(tree: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for i, key in enumerate(keys[:-1]):
        if isinstance(node, list):
            node = node[int(key)]
        else:
            if key not in node:
                raise KeyError(f"override {dotted!r}: no section {'.'.join(keys[:i + 1])!r}")
            node = node[key]
    last = keys[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        if last not in node:
            raise KeyError(f"override {dotted!r}: unknown key {last!r}; valid: {sorted(node)}")
        node[last] = value


def _merge(base: dict, update: dict, where: str = "") -> None:
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v, f"{where}{k}.")
        else:
            if k not in base:
                raise KeyError(f"unknown config key {where}{k!r}; valid: {sorted(base)}")
            base[k] = v


def load_config(path: Optional[str | os.PathLike] = None, overrides: list[str] = (),
                preset: Optional[str] = None) -> Config:
    """Defaults <- preset <- YAML file <- ``key.sub=value`` overrides (values parsed as YAML).

    The preset comes from the argument, a top-level ``preset:`` key of the file, or a
    ``preset=NAME`` override (in that priority order, lowest first).
    """
    file_data: dict = {}
    if path is not None:
        text = Path(path).read_text()
        file_data = yaml.safe_load(text) or {}
        if not isinstance(file_data, dict):
            raise ValueError(f"{path}: top level must be a mapping")
    overrides = list(overrides)
    preset = file_data.pop("preset", preset)
    rest = []
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        if key.strip() == "preset":
            preset = raw.strip()
        else:
            rest.append((key.strip(), yaml.safe_load(raw)))
    tree = config_to_dict(Config())
    if preset is not None:
        if preset not in PRESETS:
            raise KeyError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
        for item in PRESETS[preset]:
            key, raw = item.split("=", 1)
            _set_dotted(tree, key, yaml.safe_load(raw))
    _merge(tree, file_data)
    for key, value in rest:
        _set_dotted(tree, key, value)
    return config_from_dict(tree)


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
