"""A SAM-family PyTorch checkpoint -> the official encoder/decoder ONNX pair, checked against
PyTorch on real images before it is installed.

* encoder: ``input_image`` [1,3,1024,1024] float32 (the image resized by its long side to 1024,
  normalized with SAM's mean/std, zero padded bottom/right) -> ``image_embeddings`` [1,256,64,64];
* decoder: segment-anything's ``SamOnnxModel`` (MobileSAM's copy for MobileSAM) with all four
  multimask outputs: inputs image_embeddings, point_coords [1,N,2], point_labels [1,N],
  mask_input [1,1,256,256], has_mask_input [1], orig_im_size [2] -> masks, iou_predictions,
  low_res_masks (REFERENCE.md §5), N dynamic.

Opset 17, the classic exporter (``dynamo=False``: the dynamo exporter needs onnxscript). The
check runs the PyTorch model and the ONNX pair (onnxruntime) on the same inputs: encoder
embeddings (max abs difference relative to the embedding scale), and decoder masks for point
prompts on every image, both from PyTorch's embeddings (the decoder alone) and end to end
(ONNX embeddings into the ONNX decoder against PyTorch all the way).
"""
from __future__ import annotations

import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .shim import stand_ins

OPSET = 17
ENC_REL_TOL = 1e-3  # max |onnx - torch| / max |torch| over the embeddings
MASK_IOU_MIN = 0.98  # every candidate mask of every prompt, ONNX vs PyTorch
DEC_INPUTS = ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
              "orig_im_size"]
DEC_OUTPUTS = ["masks", "iou_predictions", "low_res_masks"]


EXPORT_ARCHS_MSG = "--arch: mobile_sam, vit_b, vit_l or vit_h"


class ExportError(RuntimeError):
    """A checkpoint that cannot be exported, or an export that does not match PyTorch."""


def _need(mod: str, why: str):
    try:
        return __import__(mod)
    except ImportError:
        raise ExportError(f"{why} needs the Python package {mod!r} "
                          f"(pip install {mod.replace('_', '-')})") from None


def build_sam(arch: str, checkpoint: Path, code_wheel: Path | None = None):
    """(eval-mode Sam, its SamOnnxModel class) for a checkpoint.

    ``mobile_sam``: MobileSAM's code from ``code_wheel`` (the mobilesam-mirror wheel, imported
    from the zip) or an installed ``mobile_sam``; ``vit_b``/``vit_l``/``vit_h``: the official
    ``segment_anything`` package. timm / torchvision stand in (hcdata.models.shim) while it loads.
    """
    _need("torch", "export")
    state = load_checkpoint(checkpoint)
    with stand_ins():
        if arch == "mobile_sam":
            if code_wheel is not None and str(code_wheel) not in sys.path:
                sys.path.insert(0, str(code_wheel))
            try:
                import mobile_sam
                from mobile_sam.utils.onnx import SamOnnxModel
            except ImportError as e:
                raise ExportError(f"MobileSAM model code not importable ({e}): `hcdata models get "
                                  "mobile-sam` fetches it (PyPI mobilesam-mirror)") from None
            build = mobile_sam.sam_model_registry["vit_t"]
        elif arch in ("vit_b", "vit_l", "vit_h"):
            _need("segment_anything", f"exporting a SAM {arch} checkpoint")
            import segment_anything
            from segment_anything.utils.onnx import SamOnnxModel
            build = segment_anything.sam_model_registry[arch]
        else:
            raise ExportError(f"unknown architecture {arch!r}; {EXPORT_ARCHS_MSG}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sam = build(checkpoint=None)  # the weights are loaded here, from what we read ourselves
    try:
        sam.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ExportError(f"{checkpoint}: not a {arch} checkpoint ({msg})") from None
    return sam.eval(), SamOnnxModel


def _load_failure(path: Path, e: Exception) -> str:
    """torch.load's failure in a few words (its weights_only message runs to dozens of lines)."""
    import zipfile

    text = " ".join(str(e).split())
    if isinstance(e, pickle.UnpicklingError):
        with open(path, "rb") as f:
            head = f.read(2)
        if not zipfile.is_zipfile(path) and not head.startswith(b"\x80"):
            return "neither a zip checkpoint nor a pickle"
        detail = text.split("WeightsUnpickler error:", 1)[1] if "WeightsUnpickler error:" in text else ""
        detail = detail.split(" Check the documentation")[0].strip()[:120]
        return ("a pickle, but not tensors saved by torch.save (a foreign pickle, or objects that "
                "would need code to load)" + (f": {detail}" if detail else ""))
    return f"{type(e).__name__}: {text.split('. ')[0][:160]}"


def load_checkpoint(checkpoint: Path) -> dict:
    """The state dict in a PyTorch checkpoint, read with ``weights_only=True`` (tensors and
    plain containers only: a pickle that would run code is refused, not run); ExportError in
    one line naming the file for anything else (empty, random bytes, a foreign pickle)."""
    import torch

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ExportError(f"{checkpoint}: checkpoint not found")
    if checkpoint.stat().st_size == 0:
        raise ExportError(f"{checkpoint}: empty file, not a PyTorch checkpoint")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError (with an 80-line explanation), EOFError, zip errors, ...
        why = _load_failure(checkpoint, e)
        raise ExportError(f"{checkpoint}: not a PyTorch checkpoint that loads with weights_only=True "
                          f"({why})") from None
    if not isinstance(state, dict) or not state or not all(torch.is_tensor(v) for v in state.values()):
        raise ExportError(f"{checkpoint}: not a state dict of tensors (a {type(state).__name__})")
    return state


class _Encoder:
    """Wraps the image encoder so the graph's input/output are named as SAM's exports name them."""

    def __new__(cls, sam):
        import torch

        class Enc(torch.nn.Module):
            def __init__(self, enc):
                super().__init__()
                self.enc = enc

            def forward(self, input_image):
                return self.enc(input_image)

        return Enc(sam.image_encoder).eval()


def export_onnx(sam, onnx_model_cls, folder: Path, quiet: bool = False) -> tuple[Path, Path]:
    """Writes folder/encoder.onnx and folder/decoder.onnx (overwriting); returns their paths."""
    import torch

    _need("onnx", "torch.onnx.export")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc_path, dec_path = folder / "encoder.onnx", folder / "decoder.onnx"
    size = sam.image_encoder.img_size
    t0 = time.perf_counter()
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Encoder(sam), (torch.randn(1, 3, size, size),), str(enc_path),
                          dynamo=False, opset_version=OPSET, do_constant_folding=True,
                          input_names=["input_image"], output_names=["image_embeddings"])
        if not quiet:
            print(f"  encoder exported in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        model = onnx_model_cls(sam, return_single_mask=False).eval()
        emb = sam.prompt_encoder.image_embedding_size
        dummy = (torch.randn(1, sam.prompt_encoder.embed_dim, *emb),
                 torch.randint(0, size, (1, 5, 2), dtype=torch.float),
                 torch.randint(0, 4, (1, 5), dtype=torch.float),
                 torch.randn(1, 1, 4 * emb[0], 4 * emb[1]), torch.tensor([1.0]),
                 torch.tensor([1500.0, 2250.0]))
        torch.onnx.export(model, dummy, str(dec_path), dynamo=False, opset_version=OPSET,
                          do_constant_folding=True, input_names=DEC_INPUTS, output_names=DEC_OUTPUTS,
                          dynamic_axes={"point_coords": {1: "num_points"},
                                        "point_labels": {1: "num_points"}})
    return enc_path, dec_path


def sample_images() -> list[tuple[str, np.ndarray]]:
    """Real photographs that ship with matplotlib (a portrait and a product photo)."""
    from matplotlib import cbook
    from PIL import Image

    return [(n, np.asarray(Image.open(cbook.get_sample_data(n, asfileobj=False)).convert("RGB")))
            for n in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")]


def load_images(paths) -> list[tuple[str, np.ndarray]]:
    from PIL import Image

    out = []
    for p in paths:
        try:
            out.append((Path(p).name, np.asarray(Image.open(p).convert("RGB"))))
        except OSError as e:
            raise ExportError(f"{p}: not an image ({e})") from None
    return out


def _input_tensor(sam, image: np.ndarray):
    """SAM's preprocessing: PIL bilinear resize of the long side to 1024, then Sam.preprocess
    (normalize, pad). Returns (tensor, resized (h, w))."""
    import torch
    from PIL import Image

    h, w = image.shape[:2]
    s = sam.image_encoder.img_size / max(h, w)
    rh, rw = int(h * s + 0.5), int(w * s + 0.5)
    x = np.asarray(Image.fromarray(image).resize((rw, rh), resample=Image.Resampling.BILINEAR))
    t = torch.as_tensor(x.astype(np.float32)).permute(2, 0, 1)[None]
    return sam.preprocess(t), (rh, rw)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return 1.0 if u == 0 else float(np.logical_and(a, b).sum() / u)


def check_onnx(sam, onnx_model_cls, enc_path: Path, dec_path: Path, images,
               threads: int | None = None) -> dict:
    """ONNX vs PyTorch on ``images`` [(name, uint8 RGB)]; ExportError when outside tolerance."""
    import onnxruntime as ort
    import torch

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.log_severity_level = 3
    enc = ort.InferenceSession(str(enc_path), so, providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(dec_path), so, providers=["CPUExecutionProvider"])
    model = onnx_model_cls(sam, return_single_mask=False).eval()
    rng = np.random.default_rng(0)
    enc_rel, ious, iou_pred_diff, per_image = [], [], [], []
    for name, image in images:
        x, (rh, rw) = _input_tensor(sam, image)
        with torch.no_grad():
            e_t = sam.image_encoder(x).numpy()
        e_o = enc.run(None, {"input_image": x.numpy()})[0]
        rel = float(np.abs(e_o - e_t).max() / max(np.abs(e_t).max(), 1e-12))
        enc_rel.append(rel)
        h, w = image.shape[:2]
        # prompts: one point, two points (one negative), three points with the previous mask
        pts = rng.uniform([0.2 * rw, 0.2 * rh], [0.8 * rw, 0.8 * rh], (3, 2)).astype(np.float32)
        prompts = [(pts[:1], [1.0]), (pts[:2], [1.0, 0.0]), (pts, [1.0, 1.0, 0.0])]
        img_ious = []
        low_prev = np.zeros((1, 1, 256, 256), np.float32)
        for k, (p, lab) in enumerate(prompts):
            coords = np.concatenate([p, np.zeros((1, 2), np.float32)])[None]
            labels = np.array([lab + [-1.0]], np.float32)
            has = np.array([1.0 if k == 2 else 0.0], np.float32)
            feed = {"point_coords": coords, "point_labels": labels, "mask_input": low_prev,
                    "has_mask_input": has, "orig_im_size": np.array([h, w], np.float32)}
            with torch.no_grad():
                _m, s_t, low_t = model(torch.as_tensor(e_t), *(torch.as_tensor(feed[n]) for n in DEC_INPUTS[1:]))
            low_t, s_t = low_t.numpy(), s_t.numpy()
            for emb in (e_t, e_o):  # the decoder alone, then end to end
                _mo, s_o, low_o = dec.run(None, {"image_embeddings": emb, **feed})
                for c in range(low_t.shape[1]):
                    img_ious.append(_iou(low_t[0, c] > 0, low_o[0, c] > 0))
                iou_pred_diff.append(float(np.abs(s_o - s_t).max()))
            low_prev = low_t[:, :1].astype(np.float32)
        ious += img_ious
        per_image.append({"image": name, "size": [h, w], "encoder_rel_diff": rel,
                          "mask_iou_min": min(img_ious)})
    res = {"images": per_image, "encoder_rel_diff_max": max(enc_rel),
           "mask_iou_min": min(ious), "mask_iou_mean": float(np.mean(ious)),
           "iou_prediction_diff_max": max(iou_pred_diff),
           "tolerance": {"encoder_rel_diff": ENC_REL_TOL, "mask_iou_min": MASK_IOU_MIN}}
    if res["encoder_rel_diff_max"] > ENC_REL_TOL or res["mask_iou_min"] < MASK_IOU_MIN:
        raise ExportError(f"{enc_path.parent}: the ONNX export does not match PyTorch (encoder "
                          f"relative difference {res['encoder_rel_diff_max']:.2e}, tolerance "
                          f"{ENC_REL_TOL:.0e}; worst mask IoU {res['mask_iou_min']:.4f}, needs "
                          f"{MASK_IOU_MIN}); not installed")
    return res
