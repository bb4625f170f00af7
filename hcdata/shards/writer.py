"""Write one shard: an HDF5 file under a temp name, one group per scan, one chunk per view;
``finish`` fsyncs and renames it into place (docs/format.md "Shards")."""
from __future__ import annotations

import os
import re
from pathlib import Path

import h5py
import numpy as np

from hcdata import __version__ as _tool_version
from hcdata import format as fmt
from hcdata.format import sha256_file

from .schema import BODY_GROUP, LABEL_VIEWS, LABELS, META_JSON, SCANS_GROUP, SHARD_FORMAT, SHARD_VERSION
from .source import LoadedScan, source_digest

# Chosen by bench/bench_compression.py (table in docs/shards.md): zstd level 1 (hdf5plugin) makes
# 12 % smaller files than lzf on real renders and writes/reads ~3x faster; lzf is the best codec built into h5py.
try:
    import hdf5plugin as _hdf5plugin  # noqa: F401

    DEFAULT_COMPRESSION = "zstd-1"
except ImportError:  # pragma: no cover - depends on the environment
    DEFAULT_COMPRESSION = "lzf"
LIBVER = ("v110", "latest")  # dense attribute storage: no 64 KiB limit on attributes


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
            label_source=s.label_source or "",  # "" = no labels (HDF5 attributes hold no None)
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
        fsync_dir(self.out_dir)
        return {"size": self.final.stat().st_size, "sha256": sha256_file(self.final) if hash else None,
                "scans": list(self.scan_ids), "compression": self.compression, "created": fmt.utc_now()}

    def abort(self) -> None:
        try:
            self.f.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
