"""Merge the part manifests of a job array (``index.p<i>of<n>.json``) into ``index.json``:
atomic, under the index lock, idempotent (``hcdata pack --merge``; every run without ``--part``
does it first)."""
from __future__ import annotations

import time
from pathlib import Path

from .manifest import PackReport, flock, load_manifest, supersede, write_manifest
from .schema import INDEX_FILE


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
            supersede(index, sid)
            index["scans"][sid] = e
    index["rigs"].update(part.get("rigs", {}))
    if index["split"] is None and part.get("split"):
        index["split"] = part["split"]


def merge(out_dir: str | Path, progress: bool = False) -> PackReport:
    """Fold every ``index.p<i>of<n>.json`` into ``index.json`` (atomic, under a lock; idempotent)."""
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    report = PackReport(out_dir=out_dir, manifest=out_dir / INDEX_FILE)
    with flock(out_dir / ".lock-index"):
        index = load_manifest(out_dir / INDEX_FILE)
        merge_locked(out_dir, index, report)
        write_manifest(out_dir / INDEX_FILE, index)
    report.seconds = time.perf_counter() - t0
    return report


def merge_locked(out_dir: Path, index: dict, report: PackReport) -> None:
    for p in part_manifests(out_dir):
        before = len(index["scans"])
        _fold(index, load_manifest(p), out_dir, report)
        if len(index["scans"]) != before:
            report.notes.append(f"merged {p.name}: +{len(index['scans']) - before} scans")
