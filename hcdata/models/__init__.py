"""Segmentation models the labeller can install: registry, downloader, exporter, install store.

``hcdata models get mobile-sam`` fetches the pinned MobileSAM checkpoint (and its model code),
exports it to the official SAM encoder/decoder ONNX format, checks the export against PyTorch on
real images and installs it under ``$XDG_CACHE_HOME/hcdata/models/<name>/`` with a manifest
(docs/models.md). ``hcdata annotate`` uses the installed default when no model is given.
"""
from .registry import DEFAULT_MODEL, KNOWN, FileSpec, ModelSpec, Source
from .store import Installed, ModelStoreError, installed, list_installed, models_root, verify

__all__ = ["DEFAULT_MODEL", "KNOWN", "FileSpec", "Installed", "ModelSpec", "ModelStoreError", "Source",
           "installed", "list_installed", "models_root", "verify"]
