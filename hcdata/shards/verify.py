"""Check a shards folder against its manifest and the shard schema; one Problem per finding.

    problems = verify("shards")
    for p in problems: print(p)      # "<where>: <what>"

Checks: index.json format/version; every listed shard exists with the listed size and sha256;
finished shards / part manifests not merged into the index; each shard's format, version and
completeness; each scan's schema (datasets, dtypes, shapes, one chunk per view), the manifest
entry agreeing with the shard; label and part ids in 0..27 or 255; finite cameras, orthonormal
rotations (hcdata.geometry.is_rotation), finite normalization; decoded depths finite and >= 0.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from hcdata import format as fmt
from hcdata.classes import IGNORE, NUM_CLASSES
from hcdata.format import sha256_file
from hcdata.geometry import is_rotation
from .schema import (INDEX_FILE, LABEL_VIEWS, LABELS, META_JSON, SCANS_GROUP, SHARD_FORMAT,
                     SHARD_VERSION, ShardError, decode_strs, read_index)


@dataclass(frozen=True)
class Problem:
    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


def _valid_ids(a: np.ndarray) -> bool:
    return not ((a >= NUM_CLASSES) & (a != IGNORE)).any()


def _check_scan(g: h5py.Group, entry: dict, where: str, out: list[Problem]) -> None:
    def bad(what: str) -> None:
        out.append(Problem(where, what))

    a = g.attrs
    try:
        views = decode_strs(a["view_names"])
        passes = decode_strs(a["passes"])
        H, W = int(a["height"]), int(a["width"])
        labelled = decode_strs(a["labelled_views"])
    except KeyError as e:
        return bad(f"missing attribute {e}")
    V = len(views)
    if str(a.get("label_source", "")) == "fused" and labelled != views:
        bad(f"label_source fused but {len(labelled)} of {V} views labelled (a fused set has every view)")
    for k, v in (("views", views), ("passes", passes), ("labelled_views", labelled),
                 ("height", H), ("width", W)):
        if entry.get(k) != v:
            bad(f"index {k} {entry.get(k)!r} != shard {v!r}")
    for p in passes:
        spec = fmt.PASSES.get(p)
        if spec is None:
            bad(f"unknown pass {p!r}")
            continue
        if p not in g:
            bad(f"pass {p!r} listed but no dataset")
            continue
        ds = g[p]
        shape = (V, H, W) if spec.channels == 1 else (V, H, W, spec.channels)
        if ds.shape != shape or ds.dtype != np.dtype(spec.dtype):
            bad(f"{p}: {ds.dtype}{list(ds.shape)}, expected {spec.dtype}{list(shape)}")
            continue
        if ds.chunks != (1,) + shape[1:]:
            bad(f"{p}: chunks {ds.chunks}, expected one per view {(1,) + shape[1:]}")
        for i in range(V):
            try:
                x = ds[i]
            except OSError:  # fletcher32 mismatch (or an undecodable chunk): name it, go on
                bad(f"{p}[{views[i]}]: chunk fails its checksum or cannot be decoded")
                continue
            if p in ("parts", "prior", "gt_labels") and not _valid_ids(x):
                bad(f"{p}[{views[i]}]: ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
            elif p in ("depth", "body_depth"):
                dep = fmt.decode(p, x)
                if not np.isfinite(dep).all() or (dep < 0).any():
                    bad(f"{p}[{views[i]}]: non-finite or negative depth")
    if "alpha" in passes and "depth" in passes and "alpha" in g and "depth" in g:
        _check_coverage(g, views, bad)
    try:
        K, w2c = g["K"][()], g["w2c"][()]
    except KeyError as e:
        bad(f"missing dataset {e}")
    else:
        if K.shape != (V, 3, 3) or w2c.shape != (V, 4, 4):
            bad(f"cameras: K {K.shape} / w2c {w2c.shape}, expected ({V},3,3) / ({V},4,4)")
        else:
            for i in range(V):
                if not np.isfinite(K[i]).all():
                    bad(f"camera {views[i]}: non-finite K")
                elif K[i, 0, 0] <= 0 or K[i, 1, 1] <= 0:
                    bad(f"camera {views[i]}: non-positive focal length")
                if not np.isfinite(w2c[i]).all():
                    bad(f"camera {views[i]}: non-finite w2c")
                elif not is_rotation(w2c[i, :3, :3]) or not np.allclose(w2c[i, 3], [0, 0, 0, 1]):
                    bad(f"camera {views[i]}: w2c rotation not orthonormal (or last row not 0 0 0 1)")
    if labelled:
        if LABELS not in g or LABEL_VIEWS not in g:
            bad("labelled views listed but no labels dataset")
        else:
            lab, li = g[LABELS], g[LABEL_VIEWS][()]
            if lab.shape != (len(labelled), H, W) or lab.dtype != np.uint8:
                bad(f"labels: {lab.dtype}{list(lab.shape)}, expected uint8[{len(labelled)}, {H}, {W}]")
            elif [views[i] if 0 <= i < V else None for i in li] != labelled:
                bad("label_views do not match labelled_views")
            else:
                for k in range(len(labelled)):
                    if not _valid_ids(lab[k]):
                        bad(f"labels[{labelled[k]}]: ids outside 0..{NUM_CLASSES - 1} and {IGNORE}")
    c, s = np.asarray(a.get("normalization_center", [np.nan])), a.get("normalization_scale", np.nan)
    if c.shape != (3,) or not np.isfinite(c).all() or not (np.isfinite(s) and s > 0):
        bad("normalization: missing, non-finite or non-positive scale")
    try:
        meta = json.loads(g[META_JSON][()].tobytes())
        if meta.get("scan_id") != g.name.rsplit("/", 1)[1]:
            bad(f"meta.json scan_id {meta.get('scan_id')!r} != group name")
    except (KeyError, ValueError) as e:
        bad(f"meta_json missing or not JSON ({e})")
    files, shas = decode_strs(a.get("source_files", [])), decode_strs(a.get("source_sha256", []))
    if len(files) != len(shas) or not files:
        bad("source checksums missing or malformed")
    if a.get("source_digest") != entry.get("source_digest"):
        bad("source_digest differs from the index")


def excluded_scans(shards_dir: str | Path) -> dict[str, str]:
    """Scan id -> reason of the exclusion list the last pack recorded (empty when none/unreadable)."""
    try:
        rec = read_index(Path(shards_dir)).get("excluded") or {}
    except ShardError:
        return {}
    return dict(rec.get("scans", {})) if isinstance(rec, dict) else {}


def _check_coverage(g: h5py.Group, views: list[str], bad) -> None:
    """The scan covers a pixel exactly where it has depth: alpha > 0 <=> depth > 0."""
    for i, v in enumerate(views):
        try:
            a, d = g["alpha"][i] > 0, g["depth"][i] > 0
        except (OSError, ValueError):
            continue  # already reported as a damaged chunk
        if a.shape == d.shape and (n := int((a != d).sum())):
            bad(f"view {v}: alpha and depth disagree on {n} pixels (need alpha > 0 <=> depth > 0)")


def verify(shards_dir: str | Path, data: bool = True) -> list[Problem]:
    """All problems found in a shards folder (empty list = clean).

    ``data=False`` skips the per-pixel checks (ids, depths): checksums + schema only.
    """
    root = Path(shards_dir)
    out: list[Problem] = []
    try:
        index = read_index(root)
    except ShardError as e:
        what = str(e).split(": ", 1)[-1]
        if not (root / INDEX_FILE).exists() and list(root.glob("index.p*of*.json")):
            what = "missing; part manifests not merged (run hcdata pack --merge)"
        return [Problem(str(root / INDEX_FILE), what)]
    for k in ("shards", "scans", "rigs", "split", "counts"):
        if k not in index:
            out.append(Problem(INDEX_FILE, f"missing key {k!r}"))
    if out:
        return out
    listed = set(index["shards"])
    for p in sorted(root.glob("*.h5")):
        if p.name not in listed:
            out.append(Problem(p.name, "finished shard not in index.json (unmerged part? run hcdata pack --merge)"))
    for p in sorted(root.glob("index.p*of*.json")):
        try:
            part = json.loads(p.read_text())
            missing = [s for s in part.get("scans", {}) if s not in index["scans"]]
        except ValueError as e:
            out.append(Problem(p.name, f"not valid JSON ({e})"))
            continue
        if missing:
            out.append(Problem(p.name, f"{len(missing)} scans not merged into index.json (run hcdata pack --merge)"))
    for sid in excluded_scans(root):
        if sid in index["scans"]:
            out.append(Problem(f"index.json scans/{sid}", "on the exclusion list but still listed"))
    by_shard: dict[str, list[str]] = {}
    for sid, e in index["scans"].items():
        if e.get("split") not in ("train", "val"):
            out.append(Problem(f"index.json scans/{sid}", f"split {e.get('split')!r} is not train/val"))
        if e.get("shard") not in listed:
            out.append(Problem(f"index.json scans/{sid}", f"shard {e.get('shard')!r} not listed"))
            continue
        if e.get("rig") not in index["rigs"]:
            out.append(Problem(f"index.json scans/{sid}", f"rig {e.get('rig')!r} not in rigs"))
        by_shard.setdefault(e["shard"], []).append(sid)
    c = index["counts"]
    if c.get("scans") != len(index["scans"]) or c.get("shards") != len(index["shards"]):
        out.append(Problem(INDEX_FILE, f"counts {c} do not match the listed scans/shards"))
    for name in sorted(listed):
        s = index["shards"][name]
        path = root / name
        if not path.is_file():
            out.append(Problem(name, "listed in index.json but missing"))
            continue
        if path.stat().st_size != s["size"]:
            out.append(Problem(name, f"size {path.stat().st_size} != index {s['size']}"))
        if sha256_file(path) != s["sha256"]:
            out.append(Problem(name, "sha256 does not match index.json (corrupted or modified)"))
        try:
            with h5py.File(path, "r") as f:
                if f.attrs.get("format") != SHARD_FORMAT or f.attrs.get("version") != SHARD_VERSION:
                    out.append(Problem(name, f"format/version {f.attrs.get('format')!r} "
                                             f"v{f.attrs.get('version')}, expected {SHARD_FORMAT} v{SHARD_VERSION}"))
                    continue
                if not f.attrs.get("complete"):
                    out.append(Problem(name, "not marked complete"))
                have = set(f[SCANS_GROUP]) if SCANS_GROUP in f else set()
                for sid in sorted(by_shard.get(name, [])):
                    where = f"{name}:{sid}"
                    if sid not in have:
                        out.append(Problem(where, "scan listed in index.json but absent from the shard"))
                        continue
                    if data:
                        _check_scan(f[SCANS_GROUP][sid], index["scans"][sid], where, out)
                    else:
                        _check_scan_light(f[SCANS_GROUP][sid], where, out)
        except (OSError, RuntimeError, ValueError, KeyError) as e:
            out.append(Problem(name, f"unreadable ({type(e).__name__}: {e})"))
    return out


def _check_scan_light(g: h5py.Group, where: str, out: list[Problem]) -> None:
    for k in ("view_names", "passes", "height", "width"):
        if k not in g.attrs:
            out.append(Problem(where, f"missing attribute {k!r}"))
