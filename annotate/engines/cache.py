"""Embeddings keyed by image hash + model hash: an in-memory LRU in front of .npz files."""
from __future__ import annotations

import io
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .base import Embedding, Engine, image_sha256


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

    def ready(self, key: str) -> bool:
        """In memory, or on disk for this model (a click on it will not run the encoder)."""
        with self._lock:
            if key in self._mem:
                return True
        p = self._path(key)
        return self.engine.family == "classical" or (p is not None and p.is_file())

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
        from hcdata.format import atomic_write_bytes

        buf = io.BytesIO()
        np.savez(buf, _key=np.array(key), _model=np.array(self.engine.model_hash),
                 _size=np.array(emb.size), _resized=np.array(emb.resized), **emb.arrays)
        atomic_write_bytes(p, buf.getvalue())
