"""Where models are installed and what an installed model is: a folder with a manifest.

    $HCDATA_MODELS_DIR/<name>/            (default $XDG_CACHE_HOME/hcdata/models, ~/.cache/...)
        encoder.onnx   [1,3,1024,1024] normalized, padded image -> image_embeddings [1,256,64,64]
        decoder.onnx   the official SAM multimask decoder (segment-anything's SamOnnxModel)
        manifest.json  name, family, licence, sources, sha256 + size of every file, the check
        downloads/     the checkpoint (and the model code wheel) the export was made from

A model counts as installed when its manifest parses and both ONNX files have the size the
manifest records; :func:`verify` checks the sha256 too.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from hcdata import format as fmt

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "hcdata-model"
MANIFEST_VERSION = 1
ENCODER, DECODER = "encoder.onnx", "decoder.onnx"
ENV_DIR = "HCDATA_MODELS_DIR"


class ModelStoreError(RuntimeError):
    """An installed model that cannot be used (one line naming the file)."""


def models_root(override: Path | None = None) -> Path:
    """--dir, else $HCDATA_MODELS_DIR, else $XDG_CACHE_HOME/hcdata/models (~/.cache/hcdata/models)."""
    if override is not None:
        return Path(override).expanduser()
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache).expanduser() / "hcdata" / "models"


@dataclass
class Installed:
    name: str
    folder: Path
    manifest: dict

    @property
    def encoder(self) -> Path:
        return self.folder / ENCODER

    @property
    def decoder(self) -> Path:
        return self.folder / DECODER


def check_name(name: str) -> str:
    if not fmt.SAFE_NAME.fullmatch(str(name)) or ".." in name:
        raise ModelStoreError(f"model name {str(name)[:80]!r}: use letters, digits, '_', '-', '.'")
    return name


def installed(name: str, root: Path | None = None) -> Installed | None:
    """The installed model of that name, None when there is none; ModelStoreError when its
    folder is there but broken."""
    folder = models_root(root) / check_name(name)
    mpath = folder / MANIFEST
    if not mpath.is_file():
        return None
    try:
        man = json.loads(mpath.read_text())
    except (OSError, ValueError) as e:
        raise ModelStoreError(f"{mpath}: unreadable manifest ({e}); reinstall with "
                              f"`hcdata models get {name} --force`") from None
    if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT:
        raise ModelStoreError(f"{mpath}: not an hcdata model manifest")
    files = man.get("files", {})
    for f in (ENCODER, DECODER):
        p = folder / f
        want = files.get(f, {}).get("size")
        if not p.is_file() or p.stat().st_size != want:
            raise ModelStoreError(f"{p}: missing or not the size its manifest records; reinstall "
                                  f"with `hcdata models get {name} --force`")
    return Installed(name, folder, man)


def verify(model: Installed) -> list[str]:
    """Files whose sha256 differs from the manifest's (empty: all good)."""
    from .fetch import sha256_file

    bad = []
    for f, info in model.manifest.get("files", {}).items():
        p = model.folder / f
        if not p.is_file() or sha256_file(p) != info.get("sha256"):
            bad.append(f)
    return bad


def list_installed(root: Path | None = None) -> list[Installed | tuple[str, str]]:
    """Every model folder under the root: Installed, or (name, error) for broken ones."""
    r = models_root(root)
    out = []
    if not r.is_dir():
        return out
    for d in sorted(p for p in r.iterdir() if p.is_dir() and (p / MANIFEST).exists()):
        try:
            m = installed(d.name, root)
            if m is not None:
                out.append(m)
        except ModelStoreError as e:
            out.append((d.name, str(e)))
    return out


def write_manifest(folder: Path, manifest: dict) -> Path:
    manifest = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, **manifest}
    p = Path(folder) / MANIFEST
    fmt.atomic_write_bytes(p, (json.dumps(manifest, indent=1) + "\n").encode())
    return p
