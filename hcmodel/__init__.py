"""HumanCrafter model package: config, network, DINOv2 encoder and the Gaussian rasterizer.

Public entry points (imported lazily so ``import hcmodel`` stays cheap for the CLI):
    load_config, config_to_dict, save_config, Config          (hcmodel.config)
    HumanCrafter, build_model, count_parameters, ModelOutput  (hcmodel.network)
    Gaussians                                                 (hcmodel.gaussians)
    rasterize                                                 (hcmodel.render)
"""
from importlib import import_module

_EXPORTS = {
    "Config": "config", "load_config": "config", "config_to_dict": "config",
    "config_from_dict": "config", "save_config": "config", "tiny_config": "config",
    "HumanCrafter": "network", "build_model": "network", "count_parameters": "network",
    "ModelOutput": "network", "Gaussians": "gaussians", "rasterize": "render",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
