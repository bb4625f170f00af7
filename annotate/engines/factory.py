"""Build the engine the command line asks for.

Order: ``--models DIR`` or ``--encoder/--decoder`` when given; ``--model NAME`` for a model
installed with ``hcdata models``; with none of them the installed default model (MobileSAM,
``hcdata models get mobile-sam``); the classical GrabCut fallback when nothing is installed or
``--classical`` asks for it. The engine's ``source`` says which rule chose it (the UI banner
and record.json show it).
"""
from __future__ import annotations

from pathlib import Path

from .base import Engine, EngineError
from .classical import ClassicalEngine
from .sam_onnx import OnnxSamEngine


def find_models(directory: Path) -> tuple[Path, Path]:
    """The one *encoder*.onnx and one *decoder*.onnx in a folder."""
    d = Path(directory)
    if not d.is_dir():
        raise EngineError(f"--models {d}: not a folder")
    onnx = sorted(d.glob("*.onnx"))
    enc = [p for p in onnx if "encoder" in p.name.lower()]
    dec = [p for p in onnx if "decoder" in p.name.lower()]
    if len(enc) != 1 or len(dec) != 1:
        raise EngineError(f"--models {d}: need exactly one *encoder*.onnx and one *decoder*.onnx, "
                          f"found encoders {[p.name for p in enc]}, decoders {[p.name for p in dec]}")
    return enc[0], dec[0]


def installed_engine(name: str, threads: int | None = None, required: bool = True) -> Engine | None:
    """The ONNX engine of a model installed by ``hcdata models`` (None when not installed and
    not ``required``)."""
    from hcdata.models import ModelStoreError, installed, models_root

    try:
        m = installed(name, verify=True)  # sha256 against the manifest (cached by size and mtime)
    except ModelStoreError as e:
        raise EngineError(str(e)) from None
    if m is None:
        if required:
            raise EngineError(f"model {name!r} is not installed in {models_root()}: "
                              f"`hcdata models get {name}` (or `hcdata models export`)")
        return None
    eng = OnnxSamEngine(m.encoder, m.decoder, threads=threads)
    eng.name = f"{m.name} ({eng.name}, installed)"
    eng.source = f"installed model {m.name} ({m.folder})"
    return eng


def make_engine(encoder: Path | None = None, decoder: Path | None = None,
                models: Path | None = None, threads: int | None = None, model: str | None = None,
                classical: bool = False, default: bool = True) -> Engine:
    """The engine for these options (module docstring). ``default=False`` skips the installed
    default (the classical engine when no model is named)."""
    if sum(x is not None for x in (models, model)) + bool(encoder or decoder) + classical > 1:
        raise EngineError("give one of --models DIR, --encoder/--decoder, --model NAME, --classical")
    if models is not None:
        encoder, decoder = find_models(models)
    if encoder is not None or decoder is not None:
        if encoder is None or decoder is None:
            raise EngineError("--encoder and --decoder go together (or use --models DIR)")
        eng = OnnxSamEngine(encoder, decoder, threads=threads)
        eng.source = "given files"
        return eng
    if model is not None:
        return installed_engine(model, threads)
    if not classical and default:
        from hcdata.models import DEFAULT_MODEL

        eng = installed_engine(DEFAULT_MODEL, threads, required=False)
        if eng is not None:
            return eng
        fallback = ClassicalEngine()
        fallback.source = (f"fallback: no model installed (`hcdata models get {DEFAULT_MODEL}` "
                           "installs MobileSAM)")
        return fallback
    eng = ClassicalEngine()
    eng.source = "--classical" if classical else "no model given"
    return eng
