"""Point-prompt segmentation engines: ONNX SAM / SAM2 (user-supplied models) and an OpenCV fallback.

An engine turns an RGB image into an *embedding* once (:meth:`Engine.encode`) and then answers
point prompts cheaply (:meth:`Engine.predict`). Points are in continuous image coordinates of the
view (the project's convention: pixel ``(ix, iy)`` has its centre at ``(ix + 0.5, iy + 0.5)``).

Supported ONNX families (detected from the decoder's input names):

* ``sam``  - the official segment-anything decoder export (``scripts/export_onnx_model.py``) with
  a samexporter SAM / MobileSAM encoder, either ``[1,3,1024,1024]`` (we normalize and pad) or
  ``input_image`` H×W×3 float (normalization and padding in the graph).
* ``sam2`` - samexporter's SAM2 export (``image_embed`` + ``high_res_feats_0/1``).
"""
from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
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

    def __init__(self) -> None:
        self.encode_calls = 0
        self.decode_calls = 0
        self.decode_s = 0.0  # time inside the decoder session, for Server-Timing and benches

    @property
    def model_hash(self) -> str:
        """Identifies the weights: part of every embedding cache key."""
        return self.family

    def describe(self) -> dict:
        return {"name": self.name, "family": self.family, "model_hash": self.model_hash}

    def encode(self, image: np.ndarray) -> Embedding:
        raise NotImplementedError

    def predict(self, emb: Embedding, coords: np.ndarray, labels: np.ndarray,
                mask_input: np.ndarray | None = None, region: np.ndarray | None = None) -> Prediction:
        """coords N×2 (x, y) image coordinates, labels N (1 positive, 0 negative)."""
        raise NotImplementedError


def _session(path: Path, threads: int | None):
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise EngineError(f"{path}: ONNX model not found")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.log_severity_level = 3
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
                "encoder": {"path": str(self.encoder_path), "sha256": file_sha256(self.encoder_path)},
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

    def predict(self, emb, coords, labels, mask_input=None, region=None) -> Prediction:
        coords = self.to_model_coords(emb, coords).astype(np.float32)
        labels = np.asarray(labels, np.float32).reshape(-1)
        if self.family == "sam":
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

        n_real = int((labels >= 0).sum())
        k = low.shape[0]
        if self.family == "sam" and k == 4:
            # SAM's own rule (SamOnnxModel.select_masks): one point -> best multimask output,
            # more points -> the single-mask token output 0.
            best = 1 + int(np.argmax(scores[1:])) if n_real <= 1 else 0
        else:
            best = int(np.argmax(scores))
        return Prediction(None, scores, low, best, make=make, n=k)


class ClassicalEngine(Engine):
    """No SAM weights: OpenCV GrabCut seeded by the same points, restricted to the scan mask.

    GrabCut needs a foreground colour model, which one click cannot give: the pixels within
    ``COLOR_TOL`` (CIELAB) of a positive seed's colour and connected to it start as probable
    foreground, the rest of the scan mask as probable background, seeds as sure labels.
    Candidates: (0) GrabCut's foreground parts that touch a positive seed, (1) the seeds' colour
    region alone, (2) all of GrabCut's foreground.
    """

    name = "classical (OpenCV GrabCut, no SAM)"
    family = "classical"
    SEED_RADIUS = 3
    ITERATIONS = 3
    COLOR_TOL = 18.0

    @property
    def model_hash(self) -> str:
        return f"classical-grabcut-opencv{cv2.__version__}"

    def encode(self, image: np.ndarray) -> Embedding:
        self.encode_calls += 1
        lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
        return Embedding({"image": np.ascontiguousarray(image), "lab": lab},
                         tuple(image.shape[:2]), tuple(image.shape[:2]))

    def predict(self, emb, coords, labels, mask_input=None, region=None) -> Prediction:
        h, w = emb.size
        region = np.ones((h, w), bool) if region is None else region.astype(bool)
        coords = np.asarray(coords, np.float64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        self.decode_calls += 1
        out = np.zeros((3, h, w), bool)
        empty = Prediction(out, np.zeros(3), np.zeros((3, LOW_RES, LOW_RES), np.float32), 0)
        ys, xs = np.nonzero(region)
        if not len(ys):
            return empty
        # Work inside the scan's bounding box: GrabCut's cost is per pixel.
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        reg = region[y0:y1, x0:x1]
        img = emb.arrays["image"][y0:y1, x0:x1]
        lab = emb.arrays["lab"][y0:y1, x0:x1]
        pos_seed = np.zeros(reg.shape, np.uint8)
        neg_seed = np.zeros(reg.shape, np.uint8)
        colours = []
        for (x, y), lb in zip(coords, labels):
            c = (int(np.floor(x)) - x0, int(np.floor(y)) - y0)
            cv2.circle(pos_seed if lb > 0 else neg_seed, c, self.SEED_RADIUS, 1, -1)
            if lb > 0 and 0 <= c[0] < reg.shape[1] and 0 <= c[1] < reg.shape[0]:
                colours.append(lab[max(c[1] - 2, 0):c[1] + 3, max(c[0] - 2, 0):c[0] + 3]
                               .reshape(-1, 3).mean(0))
        pos = pos_seed.astype(bool) & reg
        neg = neg_seed.astype(bool)
        if not pos.any():
            return empty
        dist = np.min([np.linalg.norm(lab - c, axis=-1) for c in colours], axis=0)
        near = (dist < self.COLOR_TOL) & reg & ~neg
        colour = self._touching(near | pos, pos)
        gc = np.where(reg, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
        gc[colour] = cv2.GC_PR_FGD
        gc[pos] = cv2.GC_FGD
        gc[neg | ~reg] = cv2.GC_BGD
        fg = colour
        if (gc == cv2.GC_PR_BGD).any() or (gc == cv2.GC_BGD).any():
            bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
            cv2.grabCut(np.ascontiguousarray(img[..., ::-1]), gc, None, bgd, fgd,
                        self.ITERATIONS, cv2.GC_INIT_WITH_MASK)
            fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)) & reg
        for k, m in enumerate((self._touching(fg, pos), colour, fg)):
            out[k, y0:y1, x0:x1] = m
        return Prediction(out, np.zeros(3), np.zeros((3, LOW_RES, LOW_RES), np.float32), 0)

    @staticmethod
    def _touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """The connected parts of ``mask`` that contain a seed pixel (all of it if none do)."""
        _n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        ids = np.unique(comp[seeds & mask])
        ids = ids[ids > 0]
        return np.isin(comp, ids) if ids.size else mask


# ---------------------------------------------------------------- embedding cache
class EmbeddingCache:
    """Embeddings keyed by image hash + model hash: an in-memory LRU in front of .npz files.

    A click never waits for the encoder when its view is cached; re-opening a scan reuses the
    files under ``<dir>/<model_hash[:16]>/<image_hash[:16]>.npz``.
    """

    def __init__(self, engine: Engine, directory: Path | None, capacity: int = 16):
        self.engine, self.capacity = engine, capacity
        self.dir = Path(directory) / engine.model_hash[:16] if directory else None
        self._mem: OrderedDict[str, Embedding] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[str, threading.Lock] = {}
        self.hits = {"memory": 0, "disk": 0, "encoded": 0}
        self.encode_s: dict[str, float] = {}

    def _put(self, key: str, emb: Embedding) -> None:
        with self._lock:
            self._mem[key] = emb
            self._mem.move_to_end(key)
            while len(self._mem) > self.capacity:
                self._mem.popitem(last=False)

    def get(self, image: np.ndarray, key: str | None = None) -> Embedding:
        key = key or image_sha256(image)
        with self._lock:
            if key in self._mem:
                self._mem.move_to_end(key)
                self.hits["memory"] += 1
                return self._mem[key]
            klock = self._key_locks.setdefault(key, threading.Lock())
        with klock:  # one encode per image even when the UI and the background worker race
            with self._lock:
                if key in self._mem:
                    self.hits["memory"] += 1
                    return self._mem[key]
            emb = self._load(key, image.shape[:2])
            if emb is None:
                t0 = time.perf_counter()
                emb = self.engine.encode(image)
                self.encode_s[key] = time.perf_counter() - t0
                self.hits["encoded"] += 1
                self._save(key, emb)
            else:
                self.hits["disk"] += 1
            self._put(key, emb)
            return emb

    def _path(self, key: str) -> Path | None:
        return self.dir / f"{key[:16]}.npz" if self.dir else None

    def _load(self, key: str, size) -> Embedding | None:
        p = self._path(key)
        if p is None or self.engine.family == "classical" or not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["_key"]) != key or str(z["_model"]) != self.engine.model_hash:
                    return None
                arrays = {k: z[k] for k in z.files if not k.startswith("_")}
                return Embedding(arrays, tuple(int(v) for v in z["_size"]),
                                 tuple(int(v) for v in z["_resized"]))
        except (OSError, ValueError, KeyError):
            return None  # a torn or foreign file: encode again and overwrite it

    def _save(self, key: str, emb: Embedding) -> None:
        p = self._path(key)
        if p is None or self.engine.family == "classical":
            return  # the classical "embedding" is the image itself
        import io

        from hcdata.format import atomic_write_bytes

        buf = io.BytesIO()
        np.savez(buf, _key=np.array(key), _model=np.array(self.engine.model_hash),
                 _size=np.array(emb.size), _resized=np.array(emb.resized), **emb.arrays)
        atomic_write_bytes(p, buf.getvalue())


# ---------------------------------------------------------------- building engines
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
