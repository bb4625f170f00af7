"""`hcdata models get` / `export`: fetch, export, check, then install atomically with a manifest.

The ONNX pair is written into a temporary folder beside the model's folder, checked against
PyTorch, then moved into place (the previous install, if any, stays usable until then).
"""
from __future__ import annotations

import datetime as _dt
import shutil
import sys
import tempfile
import time
from pathlib import Path

from . import export as ex
from . import store
from .fetch import fetch, sha256_file, user_sources
from .registry import KNOWN, ModelSpec


class ModelsError(RuntimeError):
    pass


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def install_from_checkpoint(name: str, arch: str, checkpoint: Path, root: Path | None = None,
                            code_wheel: Path | None = None, images=None, sources: dict | None = None,
                            licence: str = "as the checkpoint's", description: str = "",
                            threads: int | None = None, quiet: bool = False, sam=None) -> store.Installed:
    """Export ``checkpoint`` (or an already built ``sam`` = (module, SamOnnxModel)), check it,
    install it as ``name``. ``images``: [(name, RGB)] for the check (default: matplotlib's photos)."""
    store.check_name(name)
    folder = store.models_root(root) / name
    folder.parent.mkdir(parents=True, exist_ok=True)
    if sam is None:
        _say(f"building {arch} from {checkpoint}", quiet)
        sam = ex.build_sam(arch, checkpoint, code_wheel)
    module, onnx_cls = sam
    images = images if images is not None else ex.sample_images()
    with tempfile.TemporaryDirectory(prefix=f".{name}-", dir=folder.parent) as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        _say(f"exporting to ONNX (opset {ex.OPSET})", quiet)
        enc, dec = ex.export_onnx(module, onnx_cls, tmp, quiet)
        _say(f"checking the ONNX pair against PyTorch on {len(images)} images", quiet)
        check = ex.check_onnx(module, onnx_cls, enc, dec, images, threads)
        _say(f"  encoder max relative difference {check['encoder_rel_diff_max']:.2e}, mask IoU "
             f"min {check['mask_iou_min']:.4f} (mean {check['mask_iou_mean']:.4f})", quiet)
        import onnx
        import torch

        files = {f: {"sha256": sha256_file(tmp / f), "size": (tmp / f).stat().st_size}
                 for f in (store.ENCODER, store.DECODER)}
        manifest = {
            "name": name, "family": "sam", "arch": arch, "description": description,
            "licence": licence, "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "files": files, "sources": sources or {},
            "encoder": {"input": "input_image [1,3,1024,1024] float32, normalized and padded",
                        "output": "image_embeddings [1,256,64,64]"},
            "decoder": {"outputs": ex.DEC_OUTPUTS, "multimask": True},
            "exporter": {"torch": torch.__version__, "onnx": onnx.__version__, "opset": ex.OPSET,
                         "dynamo": False, "seconds": round(time.perf_counter() - t0, 1)},
            "check": check,
        }
        # downloads (checkpoint, code) stay where they are: the model folder's downloads/
        dl = folder / "downloads"
        if dl.is_dir():
            shutil.move(str(dl), str(tmp / "downloads"))
        store.write_manifest(tmp, manifest)
        old = folder.with_name(folder.name + ".old")
        if folder.exists():
            shutil.rmtree(old, ignore_errors=True)
            folder.rename(old)
        tmp.rename(folder)
        shutil.rmtree(old, ignore_errors=True)
        tmp.mkdir()  # TemporaryDirectory cleans up what it created
    model = store.installed(name, root)
    assert model is not None
    store.record_verified(model)  # hashed just above for the manifest: the first load hashes nothing
    return model


def get(name: str, root: Path | None = None, source: str | None = None, force: bool = False,
        threads: int | None = None, quiet: bool = False) -> tuple[store.Installed, bool]:
    """Install a known model (fetch, export, check); returns (model, whether it was done now).
    An installed copy is kept only when every file still hashes to its manifest (unchanged
    files are not hashed again, store.damaged); a damaged or broken one is installed again."""
    spec: ModelSpec | None = KNOWN.get(name)
    if spec is None:
        raise ModelsError(f"unknown model {name!r}; known: {', '.join(sorted(KNOWN))} "
                          "(`hcdata models export --checkpoint FILE` for your own)")
    try:
        have = store.installed(name, root, verify=not force)
    except store.ModelStoreError as e:  # damaged, truncated or a garbage manifest: repair
        _say(f"repairing {name}: {str(e).split('; ')[0]}", quiet)
        have = None
    if have is not None and not force:
        return have, False
    folder = store.models_root(root) / name
    dl = folder / "downloads"
    ck, ck_src = fetch(spec.checkpoint, dl, user_sources(spec.checkpoint, source) if source else (), quiet)
    wheel, wh_src = None, None
    if spec.code is not None and not _installed_module(spec.arch):
        wheel, wh_src = fetch(spec.code, dl, user_sources(spec.code, source) if source else (), quiet)

    before = _previous_sources(folder)

    def desc(key, f, src):
        prev = before.get(key) if isinstance(before.get(key), dict) else {}
        kept = prev.get("from") if prev.get("sha256") == f.sha256 and prev.get("from") else "already downloaded"
        return {"file": f"downloads/{f.name}", "sha256": f.sha256, "size": f.size, "licence": f.licence,
                "from": (src.url + (f"!{src.member}" if src.member else "")) if src else kept}

    sources = {"checkpoint": desc("checkpoint", spec.checkpoint, ck_src)}
    if wheel is not None:
        sources["code"] = desc("code", spec.code, wh_src)
    model = install_from_checkpoint(name, spec.arch, ck, root, code_wheel=wheel, sources=sources,
                                    licence=spec.licence, description=spec.description,
                                    threads=threads, quiet=quiet)
    return model, True


def _previous_sources(folder: Path) -> dict:
    """The sources the last install recorded (a reinstall from the kept download says where that
    download came from, not "already downloaded"); {} when there is no readable manifest."""
    import json

    try:
        man = json.loads((folder / store.MANIFEST).read_text())
        return man.get("sources", {}) if isinstance(man, dict) and isinstance(man.get("sources"), dict) else {}
    except (OSError, ValueError):
        return {}


def _installed_module(arch: str) -> bool:
    import importlib.util

    return arch != "mobile_sam" or importlib.util.find_spec("mobile_sam") is not None
