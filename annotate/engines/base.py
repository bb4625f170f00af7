"""The engine interface: embeddings, predictions, hashing and SAM's resize rule, shared by all families."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

LONG_SIDE = 1024
LOW_RES = 256
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], np.float32)
SAM2_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
SAM2_STD = np.array([0.229, 0.224, 0.225], np.float32)
MASK_THRESHOLD = 0.0

SAM_DECODER_INPUTS = {"image_embeddings", "point_coords", "point_labels", "mask_input",
                      "has_mask_input", "orig_im_size"}
SAM2_DECODER_INPUTS = {"image_embed", "high_res_feats_0", "high_res_feats_1", "point_coords",
                       "point_labels", "mask_input", "has_mask_input"}
SAM2_ENCODER_OUTPUTS = ("high_res_feats_0", "high_res_feats_1", "image_embed")


class EngineError(RuntimeError):
    """A model file the engine cannot use (missing, unknown family, wrong shapes)."""


@dataclass
class Embedding:
    """What the encoder produced for one image, plus the sizes needed to map coordinates."""

    arrays: dict[str, np.ndarray]
    size: tuple[int, int]  # original (H, W)
    resized: tuple[int, int]  # (H, W) inside the 1024² encoder frame


class Prediction:
    """Candidate masks of one prompt set. Full-size masks are made on demand, one candidate at a
    time: a click only ever needs the chosen one (cycling makes the next)."""

    def __init__(self, masks, scores, low_res, best, make=None, n=None):
        self.scores = np.asarray(scores, np.float32)  # K predicted IoU (0 for classical)
        self.low_res = low_res  # K×256×256 float32 logits, fed back as mask_input
        self.best = int(best)  # the candidate SAM itself would pick
        self.n = int(n if n is not None else len(masks))
        self._masks = {} if masks is None else dict(enumerate(masks))
        self._make = make

    def mask(self, i: int) -> np.ndarray:
        """H×W bool mask of candidate i."""
        if i not in self._masks:
            self._masks[i] = self._make(i)
        return self._masks[i]

    @property
    def masks(self) -> np.ndarray:
        """All candidates, K×H×W bool."""
        return np.stack([self.mask(i) for i in range(self.n)])


def file_sha256(path: Path, _memo: dict = {}) -> str:
    """sha256 of a file, memoized on (path, size, mtime) since encoders weigh up to 2.5 GB."""
    p = Path(path).resolve()
    st = p.stat()
    key = (str(p), st.st_size, st.st_mtime_ns)
    if key not in _memo:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
        _memo[key] = h.hexdigest()
    return _memo[key]


def image_sha256(image: np.ndarray) -> str:
    h = hashlib.sha256(str((image.shape, image.dtype.str)).encode())
    h.update(np.ascontiguousarray(image).tobytes())
    return h.hexdigest()


def resized_shape(h: int, w: int, long_side: int = LONG_SIDE) -> tuple[int, int]:
    """SAM's ResizeLongestSide target size."""
    s = long_side / max(h, w)
    return int(h * s + 0.5), int(w * s + 0.5)


def _resize_rgb(image: np.ndarray, h: int, w: int) -> np.ndarray:
    # SAM resizes with PIL bilinear (via torchvision); matching it keeps embeddings comparable
    # to the official predictor (OpenCV's sampler differs on downscales).
    try:
        from PIL import Image
    except ImportError:  # pillow is a project dependency; keep a path without it anyway
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.asarray(Image.fromarray(image).resize((w, h), resample=Image.Resampling.BILINEAR))


class Engine:
    """Interface. ``name`` is shown in the UI and written to the annotation record."""

    name = "engine"
    family = "none"
    source = ""  # why this engine runs (factory.make_engine): shown in the UI banner

    def __init__(self) -> None:
        self.encode_calls = 0
        self.decode_calls = 0
        self.decode_s = 0.0  # time inside the decoder session, for Server-Timing and benches

    @property
    def model_hash(self) -> str:
        """Identifies the weights: part of every embedding cache key."""
        return self.family

    def describe(self) -> dict:
        return {"name": self.name, "family": self.family, "model_hash": self.model_hash,
                "source": self.source}

    def encode(self, image: np.ndarray) -> Embedding:
        raise NotImplementedError

    def predict(self, emb: Embedding, coords: np.ndarray, labels: np.ndarray,
                mask_input: np.ndarray | None = None, region: np.ndarray | None = None,
                box: np.ndarray | None = None) -> Prediction:
        """coords N×2 (x, y) image coordinates, labels N (1 positive, 0 negative); ``box``
        (x0, y0, x1, y1) in image coordinates bounds the object; ``mask_input`` 256×256 logits
        of a previous mask (SAM's low-res frame); ``region`` clips the masks."""
        raise NotImplementedError
