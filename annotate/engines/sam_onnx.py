"""SAM / MobileSAM / SAM2 through onnxruntime; the family comes from the decoder's input names.

* ``sam``  - the official segment-anything decoder export (``scripts/export_onnx_model.py``) with
  a samexporter SAM / MobileSAM encoder, either ``[1,3,1024,1024]`` (we normalize and pad) or
  ``input_image`` H×W×3 float (normalization and padding in the graph).
* ``sam2`` - samexporter's SAM2 export (``image_embed`` + ``high_res_feats_0/1``).
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import cv2
import numpy as np

from .base import (
    LONG_SIDE,
    LOW_RES,
    MASK_THRESHOLD,
    PIXEL_MEAN,
    PIXEL_STD,
    SAM2_DECODER_INPUTS,
    SAM2_ENCODER_OUTPUTS,
    SAM2_MEAN,
    SAM2_STD,
    SAM_DECODER_INPUTS,
    Embedding,
    Engine,
    EngineError,
    Prediction,
    _resize_rgb,
    file_sha256,
    resized_shape,
)


def _session(path: Path, threads: int | None):
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise EngineError(f"{path}: ONNX model not found")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.log_severity_level = 3
    so.use_deterministic_compute = True  # same prompts, same masks (label maps are replayed)
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise EngineError(f"{path}: onnxruntime cannot load it ({e})") from None


def detect_family(decoder_inputs: set[str]) -> str:
    """'sam' or 'sam2' from the decoder's input names; EngineError for anything else."""
    if SAM_DECODER_INPUTS <= decoder_inputs:
        return "sam"
    if SAM2_DECODER_INPUTS <= decoder_inputs:
        return "sam2"
    raise EngineError(
        "unknown decoder: inputs " + ", ".join(sorted(decoder_inputs)) + ". Supported: the "
        "official SAM decoder export (" + ", ".join(sorted(SAM_DECODER_INPUTS)) + ") and "
        "samexporter's SAM2 decoder (" + ", ".join(sorted(SAM2_DECODER_INPUTS)) + "). "
        "See docs/annotate.md for how to export them.")


class OnnxSamEngine(Engine):
    """SAM / MobileSAM / SAM2 through onnxruntime; the family comes from the decoder inputs."""

    def __init__(self, encoder: Path, decoder: Path, threads: int | None = None):
        super().__init__()
        self.encoder_path, self.decoder_path = Path(encoder), Path(decoder)
        self.dec = _session(self.decoder_path, threads)
        self.enc = _session(self.encoder_path, threads)
        self.dec_inputs = {i.name: i for i in self.dec.get_inputs()}
        self.dec_outputs = [o.name for o in self.dec.get_outputs()]
        self.family = detect_family(set(self.dec_inputs))
        enc_in = self.enc.get_inputs()
        if len(enc_in) != 1:
            raise EngineError(f"{self.encoder_path}: an encoder has one input, this one has "
                              f"{[i.name for i in enc_in]}")
        self.enc_input = enc_in[0].name
        self.enc_rank = len(enc_in[0].shape)
        self.enc_outputs = [o.name for o in self.enc.get_outputs()]
        if self.family == "sam":
            if self.enc_rank not in (3, 4):
                raise EngineError(f"{self.encoder_path}: SAM encoder input {self.enc_input!r} has "
                                  f"rank {self.enc_rank}; expected [1,3,1024,1024] or H×W×3")
            self.in_graph_preprocess = self.enc_rank == 3
        else:
            missing = [n for n in SAM2_ENCODER_OUTPUTS if n not in self.enc_outputs]
            if missing:
                raise EngineError(f"{self.encoder_path}: SAM2 decoder needs encoder outputs "
                                  f"{list(SAM2_ENCODER_OUTPUTS)}, missing {missing}")
            self.in_graph_preprocess = False
        self.name = {"sam": "SAM (ONNX)", "sam2": "SAM2 (ONNX)"}[self.family]
        self._hash: str | None = None

    @property
    def model_hash(self) -> str:
        if self._hash is None:
            self._hash = hashlib.sha256(
                (file_sha256(self.encoder_path) + file_sha256(self.decoder_path)).encode()
            ).hexdigest()
        return self._hash

    def describe(self) -> dict:
        return {"name": self.name, "family": self.family, "model_hash": self.model_hash,
                "source": self.source, "encoder": {"path": str(self.encoder_path), "sha256": file_sha256(self.encoder_path)},
                "decoder": {"path": str(self.decoder_path), "sha256": file_sha256(self.decoder_path)},
                "in_graph_preprocess": self.in_graph_preprocess}

    # ------------------------------------------------------------ encoder
    def preprocess(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """uint8 RGB H×W×3 -> the encoder's input tensor and the resized (H, W)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"encoder wants uint8 RGB H×W×3, got {image.dtype} {image.shape}")
        h, w = image.shape[:2]
        if self.family == "sam2":
            # SAM2 stretches to 1024² (no aspect preservation) and normalizes in [0, 1] units.
            x = _resize_rgb(image, LONG_SIDE, LONG_SIDE).astype(np.float32) / 255.0
            x = (x - SAM2_MEAN) / SAM2_STD
            return x.transpose(2, 0, 1)[None].astype(np.float32), (LONG_SIDE, LONG_SIDE)
        rh, rw = resized_shape(h, w)
        x = _resize_rgb(image, rh, rw).astype(np.float32)
        if self.in_graph_preprocess:
            return x, (rh, rw)
        x = (x - PIXEL_MEAN) / PIXEL_STD
        out = np.zeros((1, 3, LONG_SIDE, LONG_SIDE), np.float32)  # zero pad bottom/right
        out[0, :, :rh, :rw] = x.transpose(2, 0, 1)
        return out, (rh, rw)

    def encode(self, image: np.ndarray) -> Embedding:
        x, resized = self.preprocess(image)
        outs = self.enc.run(None, {self.enc_input: x})
        self.encode_calls += 1
        named = dict(zip(self.enc_outputs, outs))
        if self.family == "sam":
            emb = named.get("image_embeddings", outs[0])
            if emb.ndim != 4 or emb.shape[1] != 256:
                raise EngineError(f"{self.encoder_path}: image embeddings of shape {emb.shape}, "
                                  "expected [1,256,64,64]")
            arrays = {"image_embeddings": emb.astype(np.float32)}
        else:
            arrays = {k: named[k].astype(np.float32) for k in SAM2_ENCODER_OUTPUTS}
        return Embedding(arrays, tuple(image.shape[:2]), resized)

    # ------------------------------------------------------------ decoder
    def to_model_coords(self, emb: Embedding, coords: np.ndarray) -> np.ndarray:
        h, w = emb.size
        c = np.asarray(coords, np.float64).reshape(-1, 2)
        if self.family == "sam":
            # SAM wants pixel indices (its prompt encoder adds the +0.5 itself).
            rh, rw = emb.resized
            return np.stack([(c[:, 0] - 0.5) * (rw / w), (c[:, 1] - 0.5) * (rh / h)], 1)
        # samexporter's SAM2 decoder adds +0.5 as well; scale to the stretched 1024² frame.
        return np.stack([(c[:, 0] - 0.5) * (LONG_SIDE / w), (c[:, 1] - 0.5) * (LONG_SIDE / h)], 1)

    def _low_res_to_image(self, low: np.ndarray, emb: Embedding) -> np.ndarray:
        """256×256 logits -> H×W logits.

        SAM upsamples to 1024², crops the resized image's part and resizes that to H×W; we do the
        same sampling in one bilinear warp straight from 256² (same pixel-centre mapping, no
        4 MB intermediate per candidate; boundary pixels agree to within the bilinear blur).
        """
        h, w = emb.size
        rh, rw = emb.resized if self.family == "sam" else (LONG_SIDE, LONG_SIDE)
        # Output pixel centre j+0.5 -> 1024-frame (j+0.5)·rw/w -> low-res index that/4 - 0.5.
        sx, sy = rw / w / 4.0, rh / h / 4.0
        M = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])
        return cv2.warpAffine(np.ascontiguousarray(low, np.float32), M, (w, h),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    def predict(self, emb, coords, labels, mask_input=None, region=None, box=None) -> Prediction:
        coords = self.to_model_coords(emb, coords).astype(np.float32)
        labels = np.asarray(labels, np.float32).reshape(-1)
        n_real = int((labels >= 0).sum()) + (box is not None)
        if box is not None:
            # SAM (and SAM2) take a box as two corner points labelled 2 and 3, after the points.
            corners = self.to_model_coords(emb, np.asarray(box, np.float64).reshape(2, 2))
            coords = np.concatenate([coords, corners.astype(np.float32)])
            labels = np.concatenate([labels, np.array([2, 3], np.float32)])
        elif self.family == "sam":
            # No box: SAM's export expects a padding point (0, 0) with label -1.
            coords = np.concatenate([coords, np.zeros((1, 2), np.float32)])
            labels = np.concatenate([labels, np.array([-1], np.float32)])
        feed = {"point_coords": coords[None], "point_labels": labels[None],
                "mask_input": np.zeros((1, 1, LOW_RES, LOW_RES), np.float32),
                "has_mask_input": np.zeros(1, np.float32)}
        if mask_input is not None:
            feed["mask_input"] = np.asarray(mask_input, np.float32).reshape(1, 1, LOW_RES, LOW_RES)
            feed["has_mask_input"] = np.ones(1, np.float32)
        feed.update(emb.arrays)
        if self.family == "sam":
            feed["orig_im_size"] = np.array(emb.size, np.float32)
        t0 = time.perf_counter()
        outs = dict(zip(self.dec_outputs, self.dec.run(None, feed)))
        self.decode_s += time.perf_counter() - t0
        self.decode_calls += 1
        scores = np.asarray(outs["iou_predictions"], np.float32).reshape(-1)
        if self.family == "sam2":
            low = outs["masks"][0]
        elif "low_res_masks" in outs:
            low = outs["low_res_masks"][0]
        else:
            low = None
        h, w = emb.size
        if low is not None:
            # Rebuild full-size masks from the 256² logits ourselves: segment-anything 1.0's
            # export freezes its crop to the tracing dummy's aspect ratio (samexporter notes it).
            low = np.ascontiguousarray(low, np.float32)

            def logits(i):
                return self._low_res_to_image(low[i], emb)
        else:
            full = outs["masks"][0]
            low = np.zeros((full.shape[0], LOW_RES, LOW_RES), np.float32)

            def logits(i):
                m = full[i]
                return m if m.shape == (h, w) else cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)

        def make(i):
            m = logits(i) > MASK_THRESHOLD
            return m & region if region is not None else m

        k = low.shape[0]
        if self.family == "sam" and k == 4:
            # SAM's own rule (SamOnnxModel.select_masks): one point -> best multimask output,
            # more points -> the single-mask token output 0.
            best = 1 + int(np.argmax(scores[1:])) if n_real <= 1 else 0
        else:
            best = int(np.argmax(scores))
        return Prediction(None, scores, low, best, make=make, n=k)
