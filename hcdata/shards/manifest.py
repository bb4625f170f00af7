"""The shards manifest (``index.json`` / ``index.<part>.json``): entries per shard and scan,
the deterministic train/val split, the exclusive lock that guards a manifest, and the report of a
pack or merge run."""
from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from hcdata import __version__ as _tool_version
from hcdata import format as fmt

from .schema import INDEX_FILE, INDEX_FORMAT, SHARD_VERSION, ShardError, read_index
from .source import LoadedScan, source_digest

DEFAULT_VAL_RATIO = 0.05
DEFAULT_SEED = 0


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


@contextmanager
def flock(path: Path):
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



def new_manifest() -> dict:
    return {"format": INDEX_FORMAT, "version": SHARD_VERSION, "shards": {}, "scans": {}, "rigs": {},
            "split": None, "counts": {}, "updated": None, "tool": f"hcdata {_tool_version}"}


def rig_id(rig) -> str:
    return hashlib.sha256(json.dumps(rig, sort_keys=True).encode()).hexdigest()[:12]


def entry_layout(meta: dict) -> str:
    """Where an entry came from: meta.json's source.layout (thuman, 2k2k, generic, synthetic for
    rendered scans; mvhumannet, multiview for ingested captures)."""
    return str((meta.get("source") or {}).get("layout") or "")


def body_record(meta: dict) -> dict:
    """Where an entry's body came from and how well it sits, from its meta.json ``body``
    (docs/format.md; values type-checked, the file is data): ``origin`` none | supplied |
    hcdata fit, the fit's ``model`` and ``model_version``, ``scan_to_body`` median / p95
    (normalized units), ``misaligned``."""
    b = meta.get("body")
    if not isinstance(b, dict) or not b:
        return {"origin": "none"}

    def text(v):
        return v[:64] if isinstance(v, str) else None

    def num(v):
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None

    s2b = b.get("scan_to_body") if isinstance(b.get("scan_to_body"), dict) else {}
    out = {"origin": text(b.get("origin")) or "supplied", "kind": text(b.get("kind")),
           "model": text(b.get("model")), "model_version": text(b.get("model_version")),
           "scan_to_body_median": num(s2b.get("median")), "scan_to_body_p95": num(s2b.get("p95")),
           "misaligned": b.get("misaligned") is True}
    return {k: v for k, v in out.items() if v is not None}


def scan_entry(s: LoadedScan, shard: str) -> dict:
    return {"shard": shard, "split": None, "views": s.views, "tiers": s.tiers, "n_views": len(s.views),
            "height": s.height, "width": s.width, "passes": s.passes, "labelled_views": s.labelled,
            "label_source": s.label_source, "layout": entry_layout(s.meta), "body": body_record(s.meta),
            "rig": rig_id(s.meta.get("rig")), "source_digest": source_digest(s.sources),
            "packed_at": fmt.utc_now(), **({"renders": s.renders} if s.renders else {})}


def id_clash(entry: dict, renders_dir: Path, sid: str) -> str | None:
    """The scan ``sid`` of ``renders_dir`` has the id of a scan packed from another renders folder
    that still holds it: one line naming both (never taken for an edit of the packed one). An
    entry without ``renders`` (older manifests), or whose folder no longer holds the scan (the
    folder moved), is no clash."""
    prev = entry.get("renders")
    here = str(Path(renders_dir).resolve())
    if not isinstance(prev, str) or not prev or prev == here:
        return None
    try:
        if not (Path(prev) / sid / fmt.META_FILE).is_file():
            return None
    except OSError:
        return None
    return (f"id clash: {sid} is in {prev} (packed) and in {here} (not packed); scan ids must differ "
            f"across the renders folders packed into one shards folder: rename one, or exclude it")


def supersede(m: dict, sid: str) -> None:
    """A scan gets a newer copy: its old shard keeps the bytes, the manifest marks them stale."""
    old = m["scans"].get(sid)
    if old is not None and old["shard"] in m["shards"]:
        sup = m["shards"][old["shard"]].setdefault("superseded", [])
        if sid not in sup:
            sup.append(sid)


def apply_split(m: dict) -> None:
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


def write_manifest(path: Path, m: dict) -> None:
    apply_split(m)
    m["updated"] = fmt.utc_now()
    fmt.atomic_write_json(path, m)


def load_manifest(path: Path) -> dict:
    if not path.is_file():
        return new_manifest()
    if path.name == INDEX_FILE:
        return read_index(path.parent)
    m = json.loads(path.read_text())
    if m.get("format") != INDEX_FORMAT or m.get("version") != SHARD_VERSION:
        raise ShardError(f"{path}: not a v{SHARD_VERSION} shards manifest")
    return m


def split_settings(val_ratio, seed, val_list, current: dict | None) -> tuple[dict | None, str | None]:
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
    no_body: list[str] = field(default_factory=list)  # packed without a body prior (no body.npz)
    no_labels: list[str] = field(default_factory=list)  # packed without one labelled foreground pixel
    fit_refused: dict[str, str] = field(default_factory=dict)  # no body: `hcdata fit` refused it (reason)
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
        refused = [s for s in self.no_body if s in self.fit_refused]
        if refused:
            from hcdata.scans.fitstate import REFUSED_FIX

            s0 = refused[0]
            out.append(f"warning: {len(refused)} of {len(self.packed) or len(refused)} packed scans have no body "
                       f"prior because `hcdata fit` refused them ({s0}: {self.fit_refused[s0]}"
                       f"{'; ' + ', '.join(refused[1:3]) if len(refused) > 1 else ''}"
                       f"{', ...' if len(refused) > 3 else ''}); `hcdata fit` skips refused scans: {REFUSED_FIX}")
        unfitted = [s for s in self.no_body if s not in self.fit_refused]
        for ids, what, fix in ((unfitted, "no body prior (body passes and prior absent; the trainer "
                                "feeds zeros)", "`hcdata fit` then `hcdata render` gives them one"),
                               (self.no_labels, "no labelled pixel (label maps missing or all "
                                "background/ignore)", "label them, or `annotate --auto` after `hcdata fit`")):
            if ids:
                out.append(f"warning: {len(ids)} of {len(self.packed) or len(ids)} packed scans have {what}: "
                           f"{', '.join(ids[:3])}{', ...' if len(ids) > 3 else ''}; {fix}")
        return out
