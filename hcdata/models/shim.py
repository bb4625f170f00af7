"""Stand-ins for the few timm / torchvision names the SAM model code imports, during export only.

MobileSAM's ``modeling/tiny_vit_sam.py`` imports ``timm.models.layers`` (DropPath, to_2tuple,
trunc_normal_) and ``timm.models.registry.register_model``; both ``mobile_sam`` and
``segment_anything`` import torchvision in their package ``__init__`` (the predictor's resize,
the mask generator's NMS). No torchvision wheel installs beside the CPU torch this project pins
(REFERENCE.md §7), and none of those functions runs when an eval-mode model is built, loaded and
exported. :func:`stand_ins` puts small modules under those names into ``sys.modules`` for the
duration of a ``with`` block, only for the names that do not import for real, and takes them out
again afterwards. The layers that matter are real (DropPath is stochastic depth; identity in eval
mode); the torchvision functions raise when called.
"""
from __future__ import annotations

import contextlib
import importlib.util
import sys
import types

import torch
from torch import nn


class DropPath(nn.Module):
    """Stochastic depth (timm's DropPath): drops whole samples in training, identity in eval."""

    def __init__(self, drop_prob: float = 0.0, scale_by_keep: bool = True):
        super().__init__()
        self.drop_prob, self.scale_by_keep = float(drop_prob or 0.0), scale_by_keep

    def forward(self, x):
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1.0 - self.drop_prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep if self.scale_by_keep else x * mask


def to_2tuple(x):
    if isinstance(x, (tuple, list)):
        return tuple(x)
    return (x, x)


def trunc_normal_(tensor, mean=0.0, std=1.0, a=-2.0, b=2.0):
    return nn.init.trunc_normal_(tensor, mean, std, a, b)


def register_model(fn):
    return fn


def _unavailable(name):
    def f(*_a, **_k):
        raise RuntimeError(f"{name} is a stand-in (hcdata.models.shim): torchvision is not "
                           "installed, and exporting a model does not need it")
    f.__name__ = name.rsplit(".", 1)[-1]
    return f


def _tree(names_attrs: dict[str, dict]) -> dict[str, types.ModuleType]:
    mods = {}
    for name, attrs in names_attrs.items():
        parts = name.split(".")
        for i in range(1, len(parts) + 1):
            n = ".".join(parts[:i])
            if n not in mods:
                m = types.ModuleType(n, "stand-in module (hcdata.models.shim)")
                m.__path__ = []
                mods[n] = m
                if i > 1:
                    setattr(mods[".".join(parts[:i - 1])], parts[i - 1], m)
        for k, v in attrs.items():
            setattr(mods[name], k, v)
    return mods


TIMM = {"timm.models.layers": {"DropPath": DropPath, "to_2tuple": to_2tuple,
                               "trunc_normal_": trunc_normal_},
        "timm.models.registry": {"register_model": register_model}}
TORCHVISION = {"torchvision.transforms.functional": {
                   "resize": _unavailable("torchvision.transforms.functional.resize"),
                   "to_pil_image": _unavailable("torchvision.transforms.functional.to_pil_image")},
               "torchvision.ops.boxes": {
                   "batched_nms": _unavailable("torchvision.ops.boxes.batched_nms"),
                   "box_area": _unavailable("torchvision.ops.boxes.box_area")}}


def _importable(top: str) -> bool:
    if top in sys.modules:
        return not getattr(sys.modules[top], "__doc__", "").startswith("stand-in module")
    try:
        return importlib.util.find_spec(top) is not None
    except (ImportError, ValueError):
        return False


@contextlib.contextmanager
def stand_ins():
    """sys.modules holds the stand-ins (for timm / torchvision when absent) inside the block."""
    added = {}
    for top, tree in (("timm", TIMM), ("torchvision", TORCHVISION)):
        if not _importable(top):
            added.update(_tree(tree))
    saved = {n: sys.modules.get(n) for n in added}
    sys.modules.update(added)
    try:
        yield sorted({n.split(".")[0] for n in added})
    finally:
        for n, old in saved.items():
            if old is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = old


__all__ = ["DropPath", "register_model", "stand_ins", "to_2tuple", "trunc_normal_", "torch"]
