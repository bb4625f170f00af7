"""Pack a renders folder into HDF5 shards + a manifest (docs/format.md, "Shards").

    report = pack("renders", "shards", target_shard_mb=1024, val_ratio=0.05, seed=0)
    print("\\n".join(report.lines()))

Crash safety: a shard is written as ``.tmp-<name>-<pid>`` and renamed when complete; the
manifest (``index.json``, or ``index.<part>.json`` for ``--part``) is rewritten atomically after
every finished shard and only ever lists finished shards. A rerun removes stale temp files,
adopts finished shards the manifest missed (killed between rename and manifest write), skips
scans already packed, and packs the rest into new shards; old shards are never rewritten.

Cluster jobs: ``part=(i, n)`` packs the scans with ``part_of(id, n) == i`` into shards named
``p<i>of<n>-<seq>.h5`` and its own manifest ``index.p<i>of<n>.json``, so jobs never touch the
same file. :func:`merge` (``hcdata pack --merge``, also done by every run without ``--part``)
folds the part manifests into ``index.json`` under a lock; it is idempotent.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np

from . import __version__ as _tool_version
from . import format as fmt
from .classes import IGNORE, NUM_CLASSES
from .format import sha256_file
from .geometry import is_rotation
from .shards import (BODY_GROUP, INDEX_FILE, INDEX_FORMAT, LABEL_VIEWS, LABELS, META_JSON,
                     SCANS_GROUP, SHARD_FORMAT, SHARD_VERSION, ShardError, read_index)

# Chosen by bench/bench_compression.py (table in docs/shards.md): zstd level 1 (hdf5plugin) makes
# 12 % smaller files than lzf on real renders and writes/reads ~3x faster; lzf is the best codec built into h5py.
try:
    import hdf5plugin as _hdf5plugin  # noqa: F401

    DEFAULT_COMPRESSION = "zstd-1"
except ImportError:  # pragma: no cover - depends on the environment
    DEFAULT_COMPRESSION = "lzf"
DEFAULT_SHARD_MB = 1024.0
DEFAULT_VAL_RATIO = 0.05
DEFAULT_SEED = 0
LIBVER = ("v110", "latest")  # dense attribute storage: no 64 KiB limit on attributes

# Test hook: called as TEST_HOOK(event, **info) at "scan_written" and "shard_renamed".
TEST_HOOK: Callable[..., None] | None = None


def _hook(event: str, **info) -> None:
    if TEST_HOOK is not None:
        TEST_HOOK(event, **info)


# ---------------------------------------------------------------- small helpers
def _u64(text: str) -> int:
    return int(hashlib.sha256(text.encode()).hexdigest()[:16], 16)


def part_of(scan_id: str, n: int) -> int:
    """The part (0..n-1) a scan belongs to; depends on the id only (stable as scans are added)."""
    return _u64(f"part:{scan_id}") % n


def hash_split(scan_id: str, val_ratio: float, seed: int) -> str:
    """'val' or 'train' from a hash of (seed, id): adding scans never moves old ones."""
    return "val" if _u64(f"{seed}:{scan_id}") / 2.0**64 < val_ratio else "train"


def read_val_list(path: str | Path) -> list[str]:
    """One scan id per line; blank lines and '#' comments ignored."""
    ids = []
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            ids.append(line)
    return sorted(set(ids))


def compression_kwargs(name: str) -> dict:
    """h5py create_dataset filter arguments for a compression name (see docs/shards.md)."""
    shuffle = name.endswith("+shuffle")
    base = name.removesuffix("+shuffle")
    if base == "none":
        kw: dict = {}
    elif base == "lzf":
        kw = {"compression": "lzf"}
    elif m := re.fullmatch(r"gzip-(\d)", base):
        kw = {"compression": "gzip", "compression_opts": int(m.group(1))}
    elif m := re.fullmatch(r"(blosc2?)-(lz4|lz4hc|zstd|zlib|blosclz)(?:-(\d))?", base):
        try:
            import hdf5plugin
        except ImportError:
            raise ValueError(f"compression {name!r} needs the hdf5plugin package") from None
        level = int(m.group(3) or 5)
        if m.group(1) == "blosc2":
            kw = dict(hdf5plugin.Blosc2(cname=m.group(2), clevel=level, filters=hdf5plugin.Blosc2.SHUFFLE))
        else:
            kw = dict(hdf5plugin.Blosc(cname=m.group(2), clevel=level, shuffle=hdf5plugin.Blosc.SHUFFLE))
        shuffle = False
    elif m := re.fullmatch(r"zstd(?:-(\d+))?", base):
        try:
            import hdf5plugin
        except ImportError:
            raise ValueError(f"compression {name!r} needs the hdf5plugin package") from None
        kw = dict(hdf5plugin.Zstd(clevel=int(m.group(1) or 3)))
    else:
        raise ValueError(f"unknown compression {name!r} (none, lzf, gzip-<0-9>, [+shuffle])")
    if shuffle:
        kw["shuffle"] = True
    return kw


@contextmanager
def _flock(path: Path):
    """An exclusive lock file; the OS releases it when the process dies (kill -9 included)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ShardError(f"{path}: another pack/merge holds this lock") from None
        yield
    finally:
        os.close(fd)


# ---------------------------------------------------------------- loading a scan
class ScanInvalid(ValueError):
    """A scan folder that cannot be packed (reported and skipped)."""


@dataclass
class LoadedScan:
    scan_id: str
    meta: dict
    meta_bytes: bytes
    passes: list[str]
    views: list[str]
    tiers: list[str]
    height: int
    width: int
    K: np.ndarray
    w2c: np.ndarray
    data: dict[str, np.ndarray]  # pass -> stored [V,H,W(,C)]
    labelled: list[str]
    labels: np.ndarray | None  # [L,H,W]
    body: dict | None
    sources: dict[str, str]  # relpath -> sha256

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.data.values()) + (0 if self.labels is None else self.labels.nbytes)


def source_digest(sources: dict[str, str]) -> str:
    """One sha256 over the sorted (path, sha256) list: changes when any source file changes."""
    h = hashlib.sha256()
    for k in sorted(sources):
        h.update(f"{k}\0{sources[k]}\n".encode())
    return h.hexdigest()


def _decode_png(buf: bytes, where: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ScanInvalid(f"{where}: unreadable PNG")
    # Same channel order as hcdata.format.read_png (RGB in memory).
    return img[..., ::-1] if img.ndim == 3 else img


def _read_bytes(path: Path, where: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ScanInvalid(f"{where}: missing") from None
    except OSError as e:
        raise ScanInvalid(f"{where}: unreadable ({e})") from None


def _scan_plan(scan_dir: Path, passes: Iterable[str] | None) -> tuple[dict, bytes, list[str], list[str], list[str]]:
    """Validate meta.json; return (meta, bytes, passes, views, labelled views)."""
    try:
        meta = fmt.read_meta(scan_dir)
    except fmt.FormatError as e:
        raise ScanInvalid(f"meta.json: {e}") from None
    meta_bytes = _read_bytes(scan_dir / fmt.META_FILE, "meta.json")
    try:
        if meta["scan_id"] != scan_dir.name:
            raise ScanInvalid(f"meta.json: scan_id {meta['scan_id']!r} != folder name {scan_dir.name!r}")
        have = list(meta["passes"])
        cams = meta["cameras"]
        views = [c["name"] for c in cams]
    except (KeyError, TypeError) as e:
        raise ScanInvalid(f"meta.json: missing or malformed field {e}") from None
    unknown = [p for p in have if p not in fmt.PASSES]
    if unknown:
        raise ScanInvalid(f"meta.json: unknown passes {unknown}")
    want = have if passes is None else list(passes)
    missing = [p for p in want if p not in have]
    if missing:
        raise ScanInvalid(f"passes {missing} not rendered (have {have})")
    if not views or len(set(views)) != len(views):
        raise ScanInvalid("meta.json: no cameras, or duplicate view names")
    ldir = scan_dir / fmt.LABELS_DIR
    labelled = [v for v in views if (ldir / f"{v}.png").is_file()]
    return meta, meta_bytes, want, views, labelled


def scan_sources(scan_dir: Path, passes: Iterable[str] | None = None) -> dict[str, str]:
    """sha256 of the files a pack of this scan reads (for change detection), without decoding."""
    scan_dir = Path(scan_dir)
    _, meta_bytes, want, views, labelled = _scan_plan(scan_dir, passes)
    rels = [f"{p}/{v}.png" for p in want for v in views] + [f"{fmt.LABELS_DIR}/{v}.png" for v in labelled]
    if (scan_dir / fmt.BODY_FILE).is_file():
        rels.append(fmt.BODY_FILE)
    out = {fmt.META_FILE: hashlib.sha256(meta_bytes).hexdigest()}
    for r in rels:
        out[r] = sha256_file(scan_dir / r) if (scan_dir / r).is_file() else "missing"
    return out


def load_scan_for_pack(scan_dir: Path, passes: Iterable[str] | None = None) -> LoadedScan:
    """Read and validate a whole scan into memory; raises ScanInvalid (never a partial result)."""
    scan_dir = Path(scan_dir)
    meta, meta_bytes, want, views, labelled = _scan_plan(scan_dir, passes)
    cams = meta["cameras"]
    try:
        sizes = {(int(c["height"]), int(c["width"])) for c in cams}
        K = np.array([c["K"] for c in cams], np.float64)
        w2c = np.array([c["w2c"] for c in cams], np.float64)
        tiers = [str(c["tier"]) for c in cams]
        center = np.asarray(meta["normalization"]["center"], np.float64)
        scale = float(meta["normalization"]["scale"])
    except (KeyError, TypeError, ValueError) as e:
        raise ScanInvalid(f"meta.json: malformed cameras/normalization ({e})") from None
    if len(sizes) != 1:
        raise ScanInvalid(f"meta.json: views of different sizes {sorted(sizes)}")
    (H, W), = sizes
    if K.shape != (len(cams), 3, 3) or w2c.shape != (len(cams), 4, 4):
        raise ScanInvalid("meta.json: K must be 3x3 and w2c 4x4")
    if not (np.isfinite(K).all() and np.isfinite(w2c).all()):
        raise ScanInvalid("meta.json: non-finite camera values")
    bad = [v for v, T in zip(views, w2c) if not is_rotation(T[:3, :3]) or not np.allclose(T[3], [0, 0, 0, 1])]
    if bad:
        raise ScanInvalid(f"meta.json: w2c is not a rigid transform for views {bad[:3]}")
    if center.shape != (3,) or not np.isfinite(center).all() or not (np.isfinite(scale) and scale > 0):
        raise ScanInvalid("meta.json: bad normalization")

    sources = {fmt.META_FILE: hashlib.sha256(meta_bytes).hexdigest()}
    data = {}
    for p in want:
        spec = fmt.PASSES[p]
        shape = (H, W) if spec.channels == 1 else (H, W, spec.channels)
        arr = np.empty((len(views),) + shape, spec.dtype)
        for i, v in enumerate(views):
            rel = f"{p}/{v}.png"
            buf = _read_bytes(scan_dir / rel, rel)
            sources[rel] = hashlib.sha256(buf).hexdigest()
            img = _decode_png(buf, rel)
            if img.shape != shape or img.dtype != np.dtype(spec.dtype):
                raise ScanInvalid(f"{rel}: {img.dtype}{list(img.shape)}, expected {spec.dtype}{list(shape)}")
            arr[i] = img
        data[p] = arr
    labels = None
    if labelled:
        labels = np.empty((len(labelled), H, W), np.uint8)
        for k, v in enumerate(labelled):
            rel = f"{fmt.LABELS_DIR}/{v}.png"
            buf = _read_bytes(scan_dir / rel, rel)
            sources[rel] = hashlib.sha256(buf).hexdigest()
            img = _decode_png(buf, rel)
            if img.shape != (H, W) or img.dtype != np.uint8:
                raise ScanInvalid(f"{rel}: {img.dtype}{list(img.shape)}, expected uint8[{H}, {W}]")
            if ((img >= NUM_CLASSES) & (img != IGNORE)).any():
                raise ScanInvalid(f"{rel}: label ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
            labels[k] = img
    body = None
    if (scan_dir / fmt.BODY_FILE).is_file():
        buf = _read_bytes(scan_dir / fmt.BODY_FILE, fmt.BODY_FILE)
        sources[fmt.BODY_FILE] = hashlib.sha256(buf).hexdigest()
        try:
            import io

            with np.load(io.BytesIO(buf), allow_pickle=False) as z:
                body = {k: z[k] for k in z.files}
        except Exception as e:  # a corrupt npz raises many kinds of errors
            raise ScanInvalid(f"{fmt.BODY_FILE}: unreadable ({e})") from None
    return LoadedScan(scan_id=scan_dir.name, meta=meta, meta_bytes=meta_bytes, passes=want, views=views,
                      tiers=tiers, height=H, width=W, K=K, w2c=w2c, data=data, labelled=labelled,
                      labels=labels, body=body, sources=sources)


# ---------------------------------------------------------------- writing a shard
class ShardWriter:
    """One shard being written under a temp name; :meth:`finish` fsyncs and renames it."""

    def __init__(self, out_dir: Path, name: str, compression: str = DEFAULT_COMPRESSION):
        self.out_dir, self.name = Path(out_dir), name
        self.final = self.out_dir / name
        self.tmp = self.out_dir / f".tmp-{name}-{os.getpid()}"
        self.comp = compression_kwargs(compression)
        self.compression = compression
        self.f = h5py.File(self.tmp, "w", libver=LIBVER)
        self.f.attrs.update(format=SHARD_FORMAT, version=SHARD_VERSION, name=name, complete=False,
                            compression=compression, created=fmt.utc_now(), tool=f"hcdata {_tool_version}")
        self.scans = self.f.create_group(SCANS_GROUP)
        self.scan_ids: list[str] = []

    def add(self, s: LoadedScan) -> None:
        g = self.scans.create_group(s.scan_id)
        for p, arr in s.data.items():
            # One chunk per view: reading k views of a scan touches exactly k chunks.
            g.create_dataset(p, data=arr, chunks=(1,) + arr.shape[1:], **self.comp)
        g.create_dataset("K", data=s.K)
        g.create_dataset("w2c", data=s.w2c)
        if s.labels is not None:
            g.create_dataset(LABELS, data=s.labels, chunks=(1,) + s.labels.shape[1:], **self.comp)
            g.create_dataset(LABEL_VIEWS, data=np.array([s.views.index(v) for v in s.labelled], np.int32))
        g.create_dataset(META_JSON, data=np.frombuffer(s.meta_bytes, np.uint8))
        if s.body is not None:
            b = g.create_group(BODY_GROUP)
            for k, v in s.body.items():
                if k == "kind":
                    b.attrs["kind"] = str(v)
                else:
                    b.create_dataset(k, data=v)
        norm = s.meta["normalization"]
        files = sorted(s.sources)
        g.attrs.update(
            scan_id=s.scan_id, view_names=s.views, tiers=s.tiers, passes=s.passes,
            labelled_views=s.labelled, height=s.height, width=s.width,
            normalization_center=np.asarray(norm["center"], np.float64),
            normalization_scale=float(norm["scale"]),
            source_to_normalized=np.asarray(norm.get("source_to_normalized", np.eye(4)), np.float64),
            source_files=files, source_sha256=[s.sources[k] for k in files],
            source_digest=source_digest(s.sources),
        )
        self.scan_ids.append(s.scan_id)

    def size(self) -> int:
        # The file's allocated size (no flush: flushing after every scan costs write speed).
        return self.f.id.get_filesize()

    def finish(self, hash: bool = True) -> dict:
        """Mark complete, fsync, rename into place; the manifest entry (sha256 None if not hash)."""
        self.f.attrs["scan_ids"] = self.scan_ids
        self.f.attrs["complete"] = True
        self.f.close()
        with open(self.tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(self.tmp, self.final)
        _fsync_dir(self.out_dir)
        return {"size": self.final.stat().st_size, "sha256": sha256_file(self.final) if hash else None,
                "scans": list(self.scan_ids), "compression": self.compression, "created": fmt.utc_now()}

    def abort(self) -> None:
        try:
            self.f.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------- manifest
def _new_manifest() -> dict:
    return {"format": INDEX_FORMAT, "version": SHARD_VERSION, "shards": {}, "scans": {}, "rigs": {},
            "split": None, "counts": {}, "updated": None, "tool": f"hcdata {_tool_version}"}


def _rig_id(rig) -> str:
    return hashlib.sha256(json.dumps(rig, sort_keys=True).encode()).hexdigest()[:12]


def _scan_entry(s: LoadedScan, shard: str) -> dict:
    return {"shard": shard, "split": None, "views": s.views, "tiers": s.tiers, "n_views": len(s.views),
            "height": s.height, "width": s.width, "passes": s.passes, "labelled_views": s.labelled,
            "rig": _rig_id(s.meta.get("rig")), "source_digest": source_digest(s.sources),
            "packed_at": fmt.utc_now()}


def _supersede(m: dict, sid: str) -> None:
    """A scan gets a newer copy: its old shard keeps the bytes, the manifest marks them stale."""
    old = m["scans"].get(sid)
    if old is not None and old["shard"] in m["shards"]:
        sup = m["shards"][old["shard"]].setdefault("superseded", [])
        if sid not in sup:
            sup.append(sid)


def _apply_split(m: dict) -> None:
    sp = m["split"] or {"method": "hash", "val_ratio": DEFAULT_VAL_RATIO, "seed": DEFAULT_SEED}
    m["split"] = sp
    val_ids = set(sp.get("val_ids", ()))
    for sid, e in m["scans"].items():
        e["split"] = (("val" if sid in val_ids else "train") if sp["method"] == "list"
                      else hash_split(sid, sp["val_ratio"], sp["seed"]))
    e_all = m["scans"].values()
    m["counts"] = {
        "scans": len(m["scans"]), "train": sum(e["split"] == "train" for e in e_all),
        "val": sum(e["split"] == "val" for e in e_all), "views": sum(e["n_views"] for e in e_all),
        "labelled_views": sum(len(e["labelled_views"]) for e in e_all), "shards": len(m["shards"]),
        "bytes": sum(s["size"] for s in m["shards"].values()),
    }


def _write_manifest(path: Path, m: dict) -> None:
    _apply_split(m)
    m["updated"] = fmt.utc_now()
    fmt.atomic_write_json(path, m)


def _load_manifest(path: Path) -> dict:
    if not path.is_file():
        return _new_manifest()
    if path.name == INDEX_FILE:
        return read_index(path.parent)
    m = json.loads(path.read_text())
    if m.get("format") != INDEX_FORMAT or m.get("version") != SHARD_VERSION:
        raise ShardError(f"{path}: not a v{SHARD_VERSION} shards manifest")
    return m


def _split_settings(val_ratio, seed, val_list, current: dict | None) -> tuple[dict | None, str | None]:
    """New split settings (None = keep the manifest's) and a note when they change."""
    if val_list is not None:
        new = {"method": "list", "val_ids": read_val_list(val_list), "file": str(val_list)}
    elif val_ratio is not None or seed is not None:
        base = current if current and current.get("method") == "hash" else {}
        new = {"method": "hash",
               "val_ratio": float(val_ratio if val_ratio is not None else base.get("val_ratio", DEFAULT_VAL_RATIO)),
               "seed": int(seed if seed is not None else base.get("seed", DEFAULT_SEED))}
    else:
        return None, None
    if current and {k: v for k, v in current.items() if k != "file"} != {k: v for k, v in new.items() if k != "file"}:
        return new, f"split settings changed from {_split_str(current)} to {_split_str(new)}"
    return new, None


def _split_str(sp: dict) -> str:
    if sp["method"] == "list":
        return f"val list ({len(sp['val_ids'])} ids)"
    return f"hash(val_ratio={sp['val_ratio']}, seed={sp['seed']})"


# ---------------------------------------------------------------- report
@dataclass
class PackReport:
    out_dir: Path
    manifest: Path
    packed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # already packed, sources unchanged
    changed: list[str] = field(default_factory=list)  # already packed, sources changed
    invalid: list[tuple[str, str]] = field(default_factory=list)  # (scan_id, reason)
    shards: list[str] = field(default_factory=list)  # written by this run
    adopted: list[str] = field(default_factory=list)  # finished shards a killed run left unlisted
    removed: list[str] = field(default_factory=list)  # stale temp files removed
    notes: list[str] = field(default_factory=list)
    bytes_in: int = 0  # stored array bytes packed
    bytes_out: int = 0  # shard bytes written
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.invalid

    def lines(self) -> list[str]:
        out = [f"packed {len(self.packed)} scans into {len(self.shards)} new shards "
               f"({self.bytes_in / 1e6:.1f} MB -> {self.bytes_out / 1e6:.1f} MB, {self.seconds:.1f} s); "
               f"{len(self.skipped)} already packed; manifest {self.manifest}"]
        out += [f"adopted finished shard {s} (a previous run stopped before listing it)" for s in self.adopted]
        out += [f"removed stale temp file {s}" for s in self.removed]
        out += [f"changed: {s}: sources differ from the packed copy" for s in self.changed]
        out += [f"skipped: {s}: {why}" for s, why in self.invalid]
        out += self.notes
        return out


# ---------------------------------------------------------------- merge
def part_manifests(out_dir: Path) -> list[Path]:
    return sorted(Path(out_dir).glob("index.p*of*.json"))


def _fold(index: dict, part: dict, out_dir: Path, report: PackReport) -> None:
    """Fold one part manifest into the index (idempotent)."""
    for name, s in part["shards"].items():
        if name not in index["shards"]:
            path = out_dir / name
            if not path.is_file() or path.stat().st_size != s["size"]:
                report.notes.append(f"merge: {name} missing or of the wrong size, not merged")
                continue
            index["shards"][name] = s
    for sid, e in part["scans"].items():
        if e["shard"] not in index["shards"]:
            continue
        cur = index["scans"].get(sid)
        if cur is None or cur["shard"] == e["shard"]:
            index["scans"][sid] = e
        elif e["packed_at"] > cur["packed_at"]:
            report.notes.append(f"merge: {sid}: newer copy in {e['shard']} replaces {cur['shard']}")
            _supersede(index, sid)
            index["scans"][sid] = e
    index["rigs"].update(part.get("rigs", {}))
    if index["split"] is None and part.get("split"):
        index["split"] = part["split"]


def merge(out_dir: str | Path, progress: bool = False) -> PackReport:
    """Fold every ``index.p<i>of<n>.json`` into ``index.json`` (atomic, under a lock; idempotent)."""
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    report = PackReport(out_dir=out_dir, manifest=out_dir / INDEX_FILE)
    with _flock(out_dir / ".lock-index"):
        index = _load_manifest(out_dir / INDEX_FILE)
        _merge_locked(out_dir, index, report)
        _write_manifest(out_dir / INDEX_FILE, index)
    report.seconds = time.perf_counter() - t0
    return report


def _merge_locked(out_dir: Path, index: dict, report: PackReport) -> None:
    for p in part_manifests(out_dir):
        before = len(index["scans"])
        _fold(index, _load_manifest(p), out_dir, report)
        if len(index["scans"]) != before:
            report.notes.append(f"merged {p.name}: +{len(index['scans']) - before} scans")


# ---------------------------------------------------------------- pack
def _parse_part(part) -> tuple[int, int] | None:
    if part is None:
        return None
    if isinstance(part, str):
        m = re.fullmatch(r"(\d+)/(\d+)", part.strip())
        if not m:
            raise ValueError(f"part must look like i/n, not {part!r}")
        part = (int(m.group(1)), int(m.group(2)))
    i, n = part
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"part {i}/{n}: need 0 <= i < n")
    return int(i), int(n)


def _adopt_orphans(out_dir: Path, prefix: str, m: dict, known: dict, report: PackReport) -> None:
    """Finished shards of this prefix that the manifest does not list: list them (or drop bad ones)."""
    for path in sorted(out_dir.glob(f"{prefix}-*.h5")):
        if path.name in m["shards"] or path.name in known:
            continue
        try:
            with h5py.File(path, "r") as f:
                if not f.attrs.get("complete"):
                    raise ShardError("not marked complete")
                entries = {}
                for sid in f[SCANS_GROUP]:
                    g = f[SCANS_GROUP][sid]
                    meta = json.loads(g[META_JSON][()].tobytes())
                    a = g.attrs
                    entries[sid] = {
                        "shard": path.name, "split": None, "views": list(a["view_names"]),
                        "tiers": list(a["tiers"]), "n_views": len(a["view_names"]),
                        "height": int(a["height"]), "width": int(a["width"]), "passes": list(a["passes"]),
                        "labelled_views": list(a["labelled_views"]), "rig": _rig_id(meta.get("rig")),
                        "source_digest": str(a["source_digest"]), "packed_at": str(f.attrs["created"])}
                    m["rigs"][_rig_id(meta.get("rig"))] = meta.get("rig")
                comp = str(f.attrs["compression"])
        except Exception as e:  # unreadable leftovers of our own prefix are dropped, and said so
            report.notes.append(f"removed unusable shard {path.name} ({e})")
            path.unlink()
            continue
        m["shards"][path.name] = {"size": path.stat().st_size, "sha256": sha256_file(path),
                                  "scans": sorted(entries), "compression": comp, "created": fmt.utc_now()}
        for sid, e in entries.items():
            if sid not in m["scans"]:
                m["scans"][sid] = e
        report.adopted.append(path.name)


def pack(renders_dir: str | Path, out_dir: str | Path, target_shard_mb: float = DEFAULT_SHARD_MB,
         workers: int = 1, part: tuple[int, int] | str | None = None, val_ratio: float | None = None,
         seed: int | None = None, val_list: str | Path | None = None,
         passes: Iterable[str] | None = None, progress: bool = True,
         compression: str | None = None, repack_changed: bool = False) -> PackReport:
    """Pack every finished, valid scan of ``renders_dir`` not yet in ``out_dir`` into new shards.

    - ``target_shard_mb``: a shard is closed once it reaches this size (scans are never split).
    - ``workers``: threads reading + decoding PNGs (cv2 and hashlib release the GIL); one writer.
    - ``part``: ``(i, n)`` or ``"i/n"``: only scans with ``part_of(id, n) == i``, own shard names
      and manifest (merge with :func:`merge`). Without it, part manifests are merged first.
    - ``val_ratio``/``seed``: hash split; ``val_list``: file of val ids (the rest is train).
      None keeps the manifest's settings (first run: 0.05 / 0).
    - ``passes``: subset to pack (default: every pass the scan has).
    - ``compression``: codec name (:func:`compression_kwargs`); None = DEFAULT_COMPRESSION.
    - ``repack_changed``: scans whose sources changed since packing get a new copy in a new
      shard (the manifest points at it); by default they are only reported.
    """
    renders_dir, out_dir = Path(renders_dir), Path(out_dir)
    t0 = time.perf_counter()
    if not renders_dir.is_dir():
        raise FileNotFoundError(f"{renders_dir}: no such renders folder")
    if passes is not None:
        passes = list(passes)
        bad = [p for p in passes if p not in fmt.PASSES]
        if bad:
            raise ValueError(f"unknown passes {bad} (known: {list(fmt.PASSES)})")
    compression = compression or DEFAULT_COMPRESSION
    compression_kwargs(compression)  # fail early on a bad name
    prt = _parse_part(part)
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = "shard" if prt is None else f"p{prt[0]:03d}of{prt[1]:03d}"
    mpath = out_dir / (INDEX_FILE if prt is None else f"index.{prefix}.json")
    report = PackReport(out_dir=out_dir, manifest=mpath)
    lock = out_dir / (".lock-index" if prt is None else f".lock-{prefix}")
    with _flock(lock):
        m = _load_manifest(mpath)
        if prt is None:
            _merge_locked(out_dir, m, report)
            known_other = _new_manifest()
        else:  # scans merged into index.json by earlier runs count as packed
            known_other = _load_manifest(out_dir / INDEX_FILE) if (out_dir / INDEX_FILE).is_file() else _new_manifest()
        new_split, note = _split_settings(val_ratio, seed, val_list, m["split"] or known_other.get("split"))
        if new_split is not None:
            m["split"] = new_split
        if note:
            report.notes.append(note)
        for tmp in out_dir.glob(f".tmp-{prefix}-*"):
            tmp.unlink()  # we hold the lock of this prefix: any temp of it is a dead run's
            report.removed.append(tmp.name)
        _adopt_orphans(out_dir, prefix, m, known_other["shards"], report)
        if report.adopted or report.removed or new_split is not None or not mpath.is_file():
            _write_manifest(mpath, m)

        # -- what to pack
        todo: list[Path] = []
        for d in sorted(p for p in renders_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            sid = d.name
            if prt is not None and part_of(sid, prt[1]) != prt[0]:
                continue
            if not (d / fmt.META_FILE).is_file():
                report.invalid.append((sid, "incomplete: no meta.json (not rendered, or rendering did not finish)"))
                continue
            entry = m["scans"].get(sid) or known_other["scans"].get(sid)
            if entry is not None:
                try:
                    digest = source_digest(scan_sources(d, entry["passes"] if passes is None else passes))
                except ScanInvalid as e:
                    report.invalid.append((sid, f"already packed, renders now invalid: {e}"))
                    continue
                if digest == entry["source_digest"]:
                    report.skipped.append(sid)
                    continue
                report.changed.append(sid)
                if not repack_changed:
                    continue
            todo.append(d)

        # -- pack them, a shard at a time
        target = target_shard_mb * 1e6
        seqs = [int(x.stem.rsplit("-", 1)[1]) for x in out_dir.glob(f"{prefix}-*.h5")]
        seq = max(seqs, default=-1) + 1
        writer: ShardWriter | None = None
        pending: list[LoadedScan] = []

        # A finished shard is hashed in a thread while the next one is written (hashlib and
        # h5py both release the GIL); it enters the manifest once hashed, in order. A kill in
        # between leaves a renamed, unlisted shard: the next run adopts it.
        hashing: list[tuple[str, dict, list[dict], Future]] = []

        def register(block: bool) -> None:
            while hashing and (block or hashing[0][3].done()):
                name, info, entries, fut = hashing.pop(0)
                info["sha256"] = fut.result()
                m["shards"][name] = info
                for e in entries:
                    _supersede(m, e["id"])
                    m["rigs"][e["entry"]["rig"]] = e["rig"]
                    m["scans"][e["id"]] = e["entry"]
                    report.packed.append(e["id"])
                _write_manifest(mpath, m)
                report.shards.append(name)
                report.bytes_out += info["size"]

        def close_shard():
            nonlocal writer, seq
            info = writer.finish(hash=False)
            _hook("shard_renamed", name=writer.name, path=writer.final)
            entries = [{"id": s.scan_id, "entry": _scan_entry(s, writer.name), "rig": s.meta.get("rig")}
                       for s in pending]
            hashing.append((writer.name, info, entries, hasher.submit(sha256_file, writer.final)))
            pending.clear()
            writer, seq = None, seq + 1

        def load(d: Path):
            try:
                return load_scan_for_pack(d, passes)
            except ScanInvalid as e:
                return e

        prog = _progress(progress, len(todo))
        try:
            with ThreadPoolExecutor(max(1, workers)) as pool, ThreadPoolExecutor(1) as hasher, prog as bar:
                task = bar.add_task("pack", total=len(todo)) if bar else None
                window = max(1, workers) + 1  # bounded read-ahead: a 512² scan is ~200 MB in memory
                futures = [pool.submit(load, d) for d in todo[:window]]
                for k, d in enumerate(todo):
                    res = futures[k].result()
                    futures[k] = None  # free the loaded arrays once written
                    if k + window < len(todo):
                        futures.append(pool.submit(load, todo[k + window]))
                    if isinstance(res, ScanInvalid):
                        report.invalid.append((d.name, str(res)))
                        if d.name in report.changed:
                            report.changed.remove(d.name)
                    else:
                        if writer is None:
                            writer = ShardWriter(out_dir, f"{prefix}-{seq:05d}.h5", compression)
                        writer.add(res)
                        pending.append(res)
                        report.bytes_in += res.nbytes
                        _hook("scan_written", scan_id=res.scan_id, shard=writer.name, n=len(pending))
                        if writer.size() >= target:
                            close_shard()
                    register(block=False)
                    if bar:
                        bar.update(task, advance=1, description=f"pack {d.name}")
                if writer is not None:
                    close_shard()
                register(block=True)
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        if report.changed and not repack_changed:
            report.notes.append(f"{len(report.changed)} changed scans not repacked (use --repack-changed)")
    report.seconds = time.perf_counter() - t0
    return report


def _progress(enabled: bool, total: int):
    if not enabled or total == 0:
        from contextlib import nullcontext

        return nullcontext(None)
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
