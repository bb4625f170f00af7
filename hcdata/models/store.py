"""Where models are installed and what an installed model is: a folder with a manifest.

    $HCDATA_MODELS_DIR/<name>/            (default $XDG_CACHE_HOME/hcdata/models, ~/.cache/...)
        encoder.onnx   [1,3,1024,1024] normalized, padded image -> image_embeddings [1,256,64,64]
        decoder.onnx   the official SAM multimask decoder (segment-anything's SamOnnxModel)
        manifest.json  name, family, licence, sources, sha256 + size of every file, the check
        .verified.json which files were last found to hash to the manifest's sha256, by their
                       size, mtime, ctime and inode (a cache: delete it any time)
        downloads/     the checkpoint (and the model code wheel) the export was made from

A model counts as installed when its manifest parses and both ONNX files have the size the
manifest records. :func:`damaged` also checks every file's sha256 against the manifest, hashing
only files changed since they were last found good (``.verified.json``); ``installed(...,
verify=True)`` (what the labeller's engine loads through) refuses a damaged model, and
:func:`verify` rehashes everything.
"""
from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from hcdata import format as fmt

MANIFEST = "manifest.json"
VERIFIED = ".verified.json"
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


def installed(name: str, root: Path | None = None, verify: bool = False) -> Installed | None:
    """The installed model of that name, None when there is none; ModelStoreError when its
    folder is there but broken, or (``verify``) when a file's sha256 is not the manifest's
    (:func:`damaged`: a file unchanged since it was last found good is not hashed again)."""
    folder = models_root(root) / check_name(name)
    mpath = folder / MANIFEST
    if not mpath.is_file():
        return None
    try:
        man = json.loads(mpath.read_text())
    except (OSError, ValueError) as e:
        raise ModelStoreError(f"{mpath}: unreadable manifest ({e}); {_fix(name)}") from None
    if not isinstance(man, dict) or man.get("format") != MANIFEST_FORMAT:
        raise ModelStoreError(f"{mpath}: not an hcdata model manifest; {_fix(name)}")
    files = man.get("files")
    if not isinstance(files, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("size"), int) and isinstance(v.get("sha256"), str)
            for v in files.values()):
        raise ModelStoreError(f"{mpath}: its 'files' are not {{name: {{sha256, size}}}}; {_fix(name)}")
    for f in (ENCODER, DECODER):
        p = folder / f
        want = files.get(f, {}).get("size")
        if not p.is_file() or p.stat().st_size != want:
            raise ModelStoreError(f"{p}: missing or not the size its manifest records; {_fix(name)}")
    model = Installed(name, folder, man)
    if verify:
        bad = damaged(model)
        if bad:
            raise ModelStoreError(damaged_message(model, bad))
    return model


def _fix(name: str) -> str:
    return (f"`hcdata models get {name}` repairs it" if _known(name) else
            f"export it again with `hcdata models export ... --name {name}`")


def damaged_message(model: Installed, bad: list[str]) -> str:
    return (f"{model.folder / bad[0]}: sha256 differs from its manifest (damaged"
            + (f", also {', '.join(bad[1:])}" if bad[1:] else "") + f"); {_fix(model.name)}")


def _known(name: str) -> bool:
    from .registry import KNOWN

    return name in KNOWN


def _stamp(st: os.stat_result) -> list[int]:
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


def _read_verified(folder: Path) -> dict:
    try:
        v = json.loads((folder / VERIFIED).read_text())
        return v if isinstance(v, dict) else {}
    except (OSError, ValueError):  # none yet, unreadable or garbage: a cache, start afresh
        return {}


def damaged(model: Installed, cached: bool = True) -> list[str]:
    """The manifest's files whose sha256 differs from the manifest's, or that are missing
    (empty: all good). With ``cached``, a file whose size, mtime, ctime and inode are those
    recorded in ``.verified.json`` when it last hashed to the same manifest sha256 is not hashed
    again; files found good are recorded there (atomically; a read-only folder just rehashes)."""
    from .fetch import sha256_file

    seen = _read_verified(model.folder) if cached else {}
    good, bad = {}, []
    for f, info in sorted(model.manifest.get("files", {}).items()):
        p = model.folder / f
        want = info.get("sha256") if isinstance(info, dict) else None
        try:
            st = p.stat()
        except OSError:
            bad.append(f)
            continue
        # the stamp from before hashing: a file changed while it was hashed is hashed again next time
        entry = {"sha256": want, "stamp": _stamp(st)}
        if seen.get(f) == entry or (want is not None and stat.S_ISREG(st.st_mode) and sha256_file(p) == want):
            good[f] = entry
        else:
            bad.append(f)
    if good != seen:
        _write_verified(model.folder, good)
    return bad


def _write_verified(folder: Path, good: dict) -> None:
    try:
        fmt.atomic_write_bytes(folder / VERIFIED, (json.dumps(good, indent=1) + "\n").encode())
    except OSError:  # a read-only folder: the next load just rehashes
        pass


def record_verified(model: Installed) -> None:
    """Record the manifest's files as found good as they are now, without hashing them: for the
    installer, whose manifest sha256 were just computed from these very files."""
    good = {}
    for f, info in model.manifest.get("files", {}).items():
        try:
            good[f] = {"sha256": info.get("sha256"), "stamp": _stamp((model.folder / f).stat())}
        except OSError:
            pass
    _write_verified(model.folder, good)


def verify(model: Installed) -> list[str]:
    """Files whose sha256 differs from the manifest's (empty: all good): every file hashed
    again, whatever ``.verified.json`` says (which is then brought up to date)."""
    return damaged(model, cached=False)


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
