"""Build the engine the command line asks for: ONNX models when given, else the classical fallback."""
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


def make_engine(encoder: Path | None = None, decoder: Path | None = None,
                models: Path | None = None, threads: int | None = None) -> Engine:
    """ONNX engine when models are given, else the classical fallback."""
    if models is not None:
        if encoder or decoder:
            raise EngineError("give either --models DIR or --encoder/--decoder, not both")
        encoder, decoder = find_models(models)
    if encoder is None and decoder is None:
        return ClassicalEngine()
    if encoder is None or decoder is None:
        raise EngineError("--encoder and --decoder go together (or use --models DIR)")
    return OnnxSamEngine(encoder, decoder, threads=threads)
