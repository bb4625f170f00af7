"""Sapiens body-part segmentation as the pre-label layer (``hcdata annotate --prelabel MODEL``).

The I/O follows Meta's own inference code (facebookresearch/sapiens, docs/prelabel.md cites it):

- input: one float32 tensor N×3×1024×768 (height × width), RGB, ``(x - mean) / std`` on 0..255
  values with mean (123.5, 116.5, 103.5) and std (58.5, 57.0, 57.5) (lite/demo/vis_seg.py; the
  training config's 123.675/116.28/103.53 and 58.395/57.12/57.375 round to these);
- output: N×28×h×w logits in the Sapiens class order (hcdata.classes, same order as the lite
  demo's GOLIATH_CLASSES), at a fraction of the input size (512×384 for the released models);
  upsampled bilinearly to the input size and arg-maxed.

A render is square; Meta's demo stretches any image to 768×1024, which would squash a person
by 4/3, so here the render is letterboxed instead (scaled to fit, centred, black bars like the
render's own background) and the logits are cut back out of the bars and resized to the view.

    model = SapiensSegmenter.load("sapiens_0.3b_goliath_..._torchscript.pt2")
    classes = model.predict(rgb)            # H×W uint8 class ids for an H×W×3 uint8 render
    layer = prelabel_layer(classes, alpha)  # 0 off the scan, 255 where it says Background on it
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hcdata import format as fmt
from hcdata.classes import IGNORE, NUM_CLASSES

INPUT_HW = (1024, 768)
MEAN = np.array([123.5, 116.5, 103.5], np.float32)
STD = np.array([58.5, 57.0, 57.5], np.float32)


class PrelabelError(RuntimeError):
    """A model file that cannot be loaded or does not have the Sapiens I/O (names the file)."""


@dataclass(frozen=True)
class Letterbox:
    """Where an image of ``src_hw`` sits inside the model input ``dst_hw``."""

    src_hw: tuple[int, int]
    dst_hw: tuple[int, int]
    scale: float
    top: int
    left: int
    size_hw: tuple[int, int]  # the scaled image's size inside the frame

    @classmethod
    def fit(cls, src_hw, dst_hw=INPUT_HW) -> "Letterbox":
        h, w = src_hw
        s = min(dst_hw[0] / h, dst_hw[1] / w)
        nh, nw = min(dst_hw[0], round(h * s)), min(dst_hw[1], round(w * s))
        return cls(tuple(src_hw), tuple(dst_hw), s, (dst_hw[0] - nh) // 2, (dst_hw[1] - nw) // 2, (nh, nw))

    def apply(self, img: np.ndarray, fill=0) -> np.ndarray:
        nh, nw = self.size_hw
        out = np.full(self.dst_hw + img.shape[2:], fill, img.dtype)
        out[self.top:self.top + nh, self.left:self.left + nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
        return out

    def invert(self, frame: np.ndarray) -> np.ndarray:
        """A map over the model input frame (any resolution proportional to it, H×W[×C]) ->
        the source image's H×W[×C]: cut the image's box out of the frame, resize it back."""
        fh, fw = frame.shape[:2]
        ky, kx = fh / self.dst_hw[0], fw / self.dst_hw[1]
        nh, nw = self.size_hw
        y0, x0 = self.top * ky, self.left * kx
        # Sample the frame at the centre of every source pixel (exact bilinear, any frame size).
        ys = y0 + (np.arange(self.src_hw[0]) + 0.5) * nh * ky / self.src_hw[0] - 0.5
        xs = x0 + (np.arange(self.src_hw[1]) + 0.5) * nw * kx / self.src_hw[1] - 0.5
        mx, my = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
        return _remap(frame, mx, my)


def _remap(frame: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    if frame.ndim == 2 or frame.shape[2] <= 4:
        return cv2.remap(frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # cv2.remap takes at most 4 channels: do the logits in groups of 4
    parts = [cv2.remap(np.ascontiguousarray(frame[..., i:i + 4]), mx, my, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE) for i in range(0, frame.shape[2], 4)]
    return np.concatenate([p.reshape(p.shape[:2] + (-1,)) for p in parts], axis=2)


def preprocess(rgb: np.ndarray, box: Letterbox) -> np.ndarray:
    """H×W×3 uint8 RGB -> 1×3×1024×768 float32, normalized as Sapiens expects."""
    x = box.apply(rgb).astype(np.float32)
    x = (x - MEAN) / STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


class SapiensSegmenter:
    """A Sapiens segmentation export: TorchScript (``*_torchscript.pt2``), torch.export
    (``*.pt2``) or ONNX (``*.onnx``)."""

    def __init__(self, path: Path, kind: str, run):
        self.path, self.kind, self._run = Path(path), kind, run

    @classmethod
    def load(cls, path, threads: int | None = None) -> "SapiensSegmenter":
        path = Path(path)
        if not path.is_file():
            raise PrelabelError(f"{path}: model file not found")
        if path.suffix.lower() == ".onnx":
            return cls(path, "onnx", _onnx_runner(path, threads))
        return cls(path, *_torch_runner(path, threads))

    def describe(self) -> dict:
        return {"source": "sapiens", "model": str(self.path), "format": self.kind,
                "sha256": fmt.sha256_file(self.path), "input_hw": list(INPUT_HW)}

    def logits(self, rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """28×h×w float32 logits over the model frame, and the letterbox used."""
        box = Letterbox.fit(rgb.shape[:2])
        x = preprocess(rgb, box)
        try:
            with _quiet_torch():
                out = self._run(x)
        except Exception as e:  # the runtimes raise many kinds (AssertionError, ORT errors, ...)
            raise PrelabelError(f"{self.path}: the model failed on a 1×3×{INPUT_HW[0]}×{INPUT_HW[1]} float32 "
                                f"input ({_why(e)})") from None
        if out.ndim != 4 or out.shape[0] != 1 or out.shape[1] != NUM_CLASSES:
            raise PrelabelError(f"{self.path}: output {list(out.shape)}, expected [1, {NUM_CLASSES}, h, w] "
                                f"(a Sapiens 28-class segmentation model)")
        return out[0], box

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """H×W uint8 class ids (0..27) for an H×W×3 uint8 RGB render."""
        lg, box = self.logits(rgb)
        # One bilinear step from the logits to each render pixel (Meta's demo upsamples the
        # logits bilinearly to the image), skipping the letterbox bars; then the arg-max.
        return box.invert(np.ascontiguousarray(lg.transpose(1, 2, 0))).argmax(-1).astype(np.uint8)


def _why(e: BaseException) -> str:
    """One line for an exception from a runtime: its type and first non-empty message line."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    line = lines[0] if lines else ""
    if len(lines) > 1 and ("TorchScript interpreter" in line or line.endswith(":")):
        line = lines[-1]  # TorchScript puts the model's own message last, after its traceback
    return f"{type(e).__name__}: {line[:200]}" if line else type(e).__name__


@contextmanager
def _quiet_torch():
    """No warnings and no torch logging while a model loads or runs: a failure is one line."""
    import logging
    import warnings

    loggers = [logging.getLogger(n) for n in ("torch", "torch.export", "torch._export", "torch.fx",
                                              "torch._dynamo", "torch.jit", "onnxruntime")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def check_input(path: Path, shape, dtype: str) -> None:
    """The model's declared input is Sapiens': N×3×1024×768 (each dimension fixed to that or
    dynamic), floating point; PrelabelError naming the file otherwise."""
    want = (1, 3) + INPUT_HW
    dims = list(shape)
    fixed = [d if isinstance(d, int) else None for d in dims]
    bad = len(dims) != 4 or any(f is not None and f != w for f, w in zip(fixed, want))
    if bad or "float" not in dtype:
        shown = "×".join(str(d) if isinstance(d, int) else "?" for d in dims)
        raise PrelabelError(f"{path}: model input {shown} {dtype}, expected N×3×{INPUT_HW[0]}×{INPUT_HW[1]} "
                            "float (RGB, Sapiens-normalized; docs/prelabel.md)")


def _onnx_runner(path: Path, threads):
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    try:
        sess = ort.InferenceSession(str(path), so, providers=ort.get_available_providers())
    except Exception as e:  # onnxruntime raises its own exception types
        raise PrelabelError(f"{path}: not a loadable ONNX model ({type(e).__name__}: {str(e)[:200]})") from None
    inputs = sess.get_inputs()
    if len(inputs) != 1:
        raise PrelabelError(f"{path}: model has {len(inputs)} inputs, expected one N×3×1024×768 image")
    inp = inputs[0]
    check_input(path, inp.shape, "float32" if inp.type == "tensor(float)" else inp.type)
    return lambda x: np.asarray(sess.run(None, {inp.name: x})[0], np.float32)


def _torch_runner(path: Path, threads):
    import torch

    if threads:
        torch.set_num_threads(threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    with _quiet_torch():
        try:
            model, kind = torch.jit.load(str(path), map_location=device), "torchscript"
        except Exception as e_jit:  # not TorchScript: maybe a torch.export archive (Meta's bfloat16)
            try:
                ep = torch.export.load(str(path))
            except Exception:
                raise PrelabelError(f"{path}: neither TorchScript nor torch.export ({_why(e_jit)})") from None
            _check_export_input(path, ep)
            try:
                model, kind = ep.module().to(device), "export"
            except Exception as e:
                raise PrelabelError(f"{path}: torch.export archive does not load ({_why(e)})") from None
    dtype = next((p.dtype for p in model.parameters()), torch.float32) if hasattr(model, "parameters") else torch.float32

    def run(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            y = model(torch.from_numpy(x).to(device, dtype))
        y = y[0] if isinstance(y, (list, tuple)) else y
        return y.float().cpu().numpy()

    return kind, run


def _check_export_input(path: Path, ep) -> None:
    """A torch.export program records its input's shape and dtype: check them at load."""
    from torch.export.graph_signature import InputKind

    names = [s.arg.name for s in ep.graph_signature.input_specs if s.kind == InputKind.USER_INPUT]
    if len(names) != 1:
        raise PrelabelError(f"{path}: model has {len(names)} inputs, expected one N×3×1024×768 image")
    node = next((n for n in ep.graph.nodes if n.op == "placeholder" and n.name == names[0]), None)
    val = node.meta.get("val") if node is not None else None
    if val is None or not hasattr(val, "shape"):
        return  # no recorded shape: checked when it runs
    shape = [int(d) if str(d).lstrip("-").isdigit() else None for d in val.shape]
    check_input(path, shape, str(val.dtype).removeprefix("torch."))


def prelabel_layer(classes: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """The pre-label map of a view: 0 off the scan (the render knows it exactly), the model's
    class on it, 255 where the model says Background on the scan (left for the annotator)."""
    mask = alpha > 0
    out = np.where(mask, classes, 0).astype(np.uint8)
    out[mask & (classes == 0)] = IGNORE
    return out


def prelabel_views(model: SapiensSegmenter, scan, views) -> dict[str, np.ndarray]:
    """{view: pre-label map} for a RenderedScan's views."""
    return {v: prelabel_layer(model.predict(scan.read(v, "rgb")), scan.read(v, "alpha")) for v in views}


def prelabel_record(passes, use_prior: bool, model: SapiensSegmenter | None = None) -> dict:
    """record.json's "prelabel": which layer the labels started from (docs/prelabel.md)."""
    if model is not None:
        return model.describe()
    source = "none" if not use_prior else ("garment" if "prior" in passes else
                                            "body" if "parts" in passes else "none")
    return {"source": source, "model": None, "sha256": None}
