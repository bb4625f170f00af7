"""Read packed shards (written by ``hcdata pack``, see docs/format.md "Shards").

    ss = open_shards("shards")                       # reads shards/index.json only
    ids = ss.scans("train")
    out = ss.read(ids[0], views=[0, 5, 17], passes=["rgb", "depth"])
    out["rgb"]    # uint8 [3,H,W,3];  out["depth"]: float32 [3,H,W] (hcdata.format.decode)
    cams = ss.cameras(ids[0], views=[0, 5, 17])     # {"K": [3,3,3], "w2c": [3,4,4], ...}

Fork/spawn safe: HDF5 files are opened lazily, per process (``os.getpid()`` is checked on every
access), and a pickled ShardSet carries no handle, so build it in the main process and hand it
to torch DataLoader workers as is.
"""
from __future__ import annotations

import json
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from hcdata import format as fmt
from hcdata.renders import Camera, Normalization

from .schema import (BODY_GROUP, LABELS, META_JSON, SCANS_GROUP, ShardError, ShardReadError, decode_strs,
                     hdf5plugin, needs_plugin, read_index)


class ShardSet:
    """All scans of a shards folder, by id. Picklable; opens HDF5 files lazily per process.

    Views are given as names (``"full_000"``) or integer indices into the scan's view list
    (:meth:`view_names`); results keep the order asked for (repeats allowed).
    """

    def __init__(self, shards_dir: str | Path, validate: bool = False):
        self.root = Path(shards_dir)
        self.index = read_index(self.root)
        self._scans: dict[str, dict] = self.index["scans"]
        if validate:
            self.validate()
        self._reset()

    # ---- per-process handles (never pickled, never shared across a fork)
    def _reset(self) -> None:
        self._pid = os.getpid()
        self._files: dict[str, h5py.File] = {}
        self._groups: dict[str, h5py.Group] = {}
        # Dataset objects cached: h5py's g[name] lookup costs more than reading a small chunk.
        self._datasets: dict[tuple[str, str], h5py.Dataset] = {}
        self._lock = threading.Lock()

    def __getstate__(self):
        return {"root": self.root, "index": self.index}

    def __setstate__(self, state):
        self.root, self.index = state["root"], state["index"]
        self._scans = self.index["scans"]
        self._reset()

    def _check_pid(self) -> None:
        if self._pid != os.getpid():
            # A forked child: drop the parent's objects without using them (no close either:
            # the ids belong to the parent's HDF5 state).
            self._reset()

    def _group(self, scan_id: str) -> h5py.Group:
        self._check_pid()
        g = self._groups.get(scan_id)
        if g is not None:
            return g
        entry = self.info(scan_id)
        with self._lock:
            f = self._files.get(entry["shard"])
            if f is None:
                path = self.root / entry["shard"]
                try:
                    f = h5py.File(path, "r")
                except OSError as e:
                    raise ShardError(f"{path}: cannot open ({e})") from None
                comp = str(f.attrs.get("compression", "none"))
                if hdf5plugin is None and needs_plugin(comp):
                    f.close()
                    raise ShardError(f"{path}: compressed with {comp}: pip install hdf5plugin to read it")
                self._files[entry["shard"]] = f
            try:
                g = f[SCANS_GROUP][scan_id]
            except KeyError:
                raise ShardError(f"{f.filename}: scan {scan_id!r} listed in the index is missing") from None
            self._groups[scan_id] = g
        return g

    def _dataset(self, scan_id: str, name: str) -> h5py.Dataset:
        self._check_pid()
        ds = self._datasets.get((scan_id, name))
        if ds is None:
            ds = self._group(scan_id)[name]
            self._datasets[scan_id, name] = ds
        return ds

    def _read(self, scan_id: str, ds: h5py.Dataset, index=(), what: str = ""):
        """``ds[index]``; a chunk that fails its checksum raises ShardReadError naming it."""
        try:
            return ds[index]
        except OSError as e:
            raise ShardReadError.at(self.root / self.info(scan_id)["shard"], scan_id,
                                    what or ds.name.rsplit("/", 1)[-1], e) from None

    def close(self) -> None:
        """Close this process's files (they reopen on the next access)."""
        if self._pid == os.getpid():
            for f in self._files.values():
                f.close()
        self._reset()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- the index (no HDF5 access)
    def scans(self, split: str | None = None) -> list[str]:
        """Scan ids, sorted; ``split`` "train" or "val" filters by the index's split."""
        if split not in (None, "train", "val"):
            raise ValueError(f"split must be 'train', 'val' or None, not {split!r}")
        return sorted(s for s, e in self._scans.items() if split is None or e["split"] == split)

    def __len__(self) -> int:
        return len(self._scans)

    def __contains__(self, scan_id: str) -> bool:
        return scan_id in self._scans

    def info(self, scan_id: str) -> dict:
        """The index entry: shard, split, n_views, height, width, passes, labelled_views, rig, ..."""
        try:
            return self._scans[scan_id]
        except KeyError:
            raise KeyError(f"{self.root}: no scan {scan_id!r}") from None

    def split(self, scan_id: str) -> str:
        return self.info(scan_id)["split"]

    def view_names(self, scan_id: str) -> list[str]:
        return list(self.info(scan_id)["views"])

    def passes(self, scan_id: str) -> list[str]:
        return list(self.info(scan_id)["passes"])

    def labelled_views(self, scan_id: str) -> list[str]:
        """Names of the views that have an annotated label map."""
        return list(self.info(scan_id)["labelled_views"])

    def rig(self, scan_id: str) -> dict:
        """The render config (rig) the scan was rendered with."""
        return self.index["rigs"][self.info(scan_id)["rig"]]

    def view_indices(self, scan_id: str, views: Sequence[int | str] | None = None) -> list[int]:
        """Resolve view names / indices (None = all views) to indices."""
        names = self.info(scan_id)["views"]
        if views is None:
            return list(range(len(names)))
        if isinstance(views, (str, int, np.integer)):
            views = [views]
        out = []
        for v in views:
            if isinstance(v, (int, np.integer)):
                i = int(v)
                if not -len(names) <= i < len(names):
                    raise IndexError(f"scan {scan_id!r}: view index {i} out of range ({len(names)} views)")
                out.append(i % len(names))
            else:
                try:
                    out.append(names.index(v))
                except ValueError:
                    raise KeyError(f"scan {scan_id!r}: no view named {v!r}") from None
        return out

    # ---- pixel data
    def read_stored(self, scan_id: str, views: Sequence[int | str] | None = None,
                    passes: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Pass -> stored integers [n,H,W(,C)], exactly as in the renders PNGs."""
        idx = self.view_indices(scan_id, views)
        have = self.info(scan_id)["passes"]
        passes = list(have if passes is None else ([passes] if isinstance(passes, str) else passes))
        out = {}
        for p in passes:
            if p not in have:
                raise KeyError(f"scan {scan_id!r}: pass {p!r} not packed (have {have})")
            ds = self._dataset(scan_id, p)
            names = self.info(scan_id)["views"]
            # One chunk per view; ds[i] measured faster than read_direct for whole chunks.
            if len(idx) == 1:
                out[p] = self._read(scan_id, ds, idx[0], f"pass {p!r} view {names[idx[0]]!r}")[None]
            else:
                arr = np.empty((len(idx),) + ds.shape[1:], ds.dtype)
                for k, i in enumerate(idx):
                    arr[k] = self._read(scan_id, ds, i, f"pass {p!r} view {names[i]!r}")
                out[p] = arr
        return out

    def read(self, scan_id: str, views: Sequence[int | str] | None = None,
             passes: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Pass -> decoded arrays [n,H,W(,C)] (float32 depth/normals, uint8 otherwise).

        Bit-identical to ``RenderedScan.read`` of the renders the shard was packed from.
        """
        return {p: fmt.decode(p, a) for p, a in self.read_stored(scan_id, views, passes).items()}

    def labels(self, scan_id: str, views: Sequence[int | str] | None = None,
               fill_unlabelled: bool = False) -> np.ndarray:
        """uint8 [n,H,W] class ids (0..27, 255 = unlabelled) for ``views`` (None = labelled ones).

        An unlabelled view raises KeyError unless ``fill_unlabelled``: then it is all 255.
        """
        e = self.info(scan_id)
        if views is None:
            views = e["labelled_views"]
        idx = self.view_indices(scan_id, views)
        slot = {self.view_indices(scan_id, [v])[0]: k for k, v in enumerate(e["labelled_views"])}
        out = np.full((len(idx), e["height"], e["width"]), 255, np.uint8)
        ds = self._dataset(scan_id, LABELS) if any(i in slot for i in idx) else None
        for k, i in enumerate(idx):
            if i in slot:
                out[k] = self._read(scan_id, ds, slot[i], f"labels view {e['views'][i]!r}")
            elif not fill_unlabelled:
                raise KeyError(f"scan {scan_id!r}: view {e['views'][i]!r} has no labels")
        return out

    def cameras(self, scan_id: str, views: Sequence[int | str] | None = None) -> dict:
        """{"names", "tiers", "K" float64 [n,3,3], "w2c" float64 [n,4,4] (OpenCV), "width", "height"}."""
        e = self.info(scan_id)
        idx = self.view_indices(scan_id, views)
        K = self._read(scan_id, self._dataset(scan_id, "K"))
        w2c = self._read(scan_id, self._dataset(scan_id, "w2c"))
        return {"names": [e["views"][i] for i in idx], "tiers": [e["tiers"][i] for i in idx],
                "K": K[idx], "w2c": w2c[idx], "width": e["width"], "height": e["height"]}

    def camera_objects(self, scan_id: str) -> list[Camera]:
        """The scan's cameras as :class:`hcdata.renders.Camera` (from the packed meta.json)."""
        return [Camera.from_json(c) for c in self.meta(scan_id)["cameras"]]

    def normalization(self, scan_id: str) -> Normalization:
        g = self._group(scan_id)
        return Normalization(center=np.asarray(g.attrs["normalization_center"], np.float64),
                             scale=float(g.attrs["normalization_scale"]))

    def meta(self, scan_id: str) -> dict:
        """The scan's meta.json, as packed (verbatim)."""
        raw = self._read(scan_id, self._group(scan_id)[META_JSON], (), "meta.json")
        try:
            return json.loads(raw.tobytes())
        except ValueError as e:
            raise ShardReadError.at(self.root / self.info(scan_id)["shard"], scan_id, "meta.json", e) from None

    def source_checksums(self, scan_id: str) -> dict[str, str]:
        """sha256 of every source file (path relative to the scan folder)."""
        g = self._group(scan_id)
        return dict(zip(decode_strs(g.attrs["source_files"]), decode_strs(g.attrs["source_sha256"])))

    def body(self, scan_id: str) -> dict | None:
        """Normalized body mesh {vertices, faces, parts, kind} or None (rendered without body)."""
        g = self._group(scan_id)
        if BODY_GROUP not in g:
            return None
        b = g[BODY_GROUP]
        out = {k: self._read(scan_id, b[k], (), f"body {k!r}") for k in b}
        out["kind"] = np.array(b.attrs.get("kind", ""))
        return out

    # ---- integrity
    def validate(self) -> None:
        """sha256 and size of every shard against the index; raises ShardError on a mismatch."""
        for name, s in self.index["shards"].items():
            path = self.root / name
            if not path.is_file():
                raise ShardError(f"{path}: listed in the index but missing")
            if path.stat().st_size != s["size"]:
                raise ShardError(f"{path}: size {path.stat().st_size} != index {s['size']}")
            if fmt.sha256_file(path) != s["sha256"]:
                raise ShardError(f"{path}: sha256 does not match the index")

    def __repr__(self) -> str:
        return f"ShardSet({str(self.root)!r}, {len(self)} scans, {len(self.index['shards'])} shards)"


def open_shards(shards_dir: str | Path, validate: bool = False) -> ShardSet:
    """Open a shards folder (reads index.json; HDF5 files open on first use, per process).

    ``validate=True`` checks every shard's size and sha256 against the index first.
    """
    return ShardSet(shards_dir, validate=validate)
