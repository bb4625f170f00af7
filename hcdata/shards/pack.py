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

import json
import re
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import h5py

from hcdata import format as fmt
from hcdata import publish
from hcdata.format import sha256_file

from .manifest import (DEFAULT_SEED, DEFAULT_VAL_RATIO, PackReport, flock, hash_split, id_clash, load_manifest,
                       new_manifest, entry_layout, part_of, read_val_list, rig_id, scan_entry, split_settings,
                       supersede, write_manifest)
from .merge import merge, merge_locked, part_manifests
from .schema import INDEX_FILE, META_JSON, SCANS_GROUP, ShardError
from .source import LABEL_CHOICES, LoadedScan, ScanInvalid, load_scan_for_pack, scan_sources, source_digest
from .writer import DEFAULT_COMPRESSION, ShardWriter, compression_kwargs, is_disk_full

DEFAULT_SHARD_MB = 1024.0
# The curation exclusion list (hcdata report --exclude-flagged writes it): "<id> <reason>" lines,
# inside the renders folder it curates (two renders folders never share one list).
EXCLUDE_FILE = Path("exclude.txt")
LEGACY_EXCLUDE_FILE = Path("curation") / "exclude.txt"  # beside the renders folder, before issue 21
_EXCLUDE_ID = fmt.SAFE_NAME  # the one safe-name pattern (hcdata.format)
# The pack API in one import (tests, benches and the CLI use it): pack, merge, split helpers.
__all__ = ["DEFAULT_COMPRESSION", "DEFAULT_SEED", "DEFAULT_SHARD_MB", "DEFAULT_VAL_RATIO", "PackReport",
           "ShardWriter", "compression_kwargs", "hash_split", "load_scan_for_pack", "merge", "pack",
           "part_manifests", "part_of", "read_exclude_list", "read_val_list"]

# Test hook: called as TEST_HOOK(event, **info) at "scan_written" and "shard_renamed".
TEST_HOOK: Callable[..., None] | None = None


def _hook(event: str, **info) -> None:
    if TEST_HOOK is not None:
        TEST_HOOK(event, **info)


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


def default_exclude_path(renders_dir: str | Path) -> Path:
    """``<renders>/exclude.txt``: the list belongs to the renders folder it curates."""
    return Path(renders_dir) / EXCLUDE_FILE


def legacy_exclude_note(renders_dir: str | Path) -> str | None:
    """A note when the old shared list (``curation/exclude.txt`` beside the renders folder) is
    there but the renders folder has none: it is no longer read."""
    old = Path(renders_dir).resolve().parent / LEGACY_EXCLUDE_FILE
    if old.is_file() and not default_exclude_path(renders_dir).is_file():
        return (f"{old}: no longer read (an exclusion list now lives in its renders folder); "
                f"move it to {default_exclude_path(renders_dir)}")
    return None


def exclude_line(sid: str, reason: str) -> str:
    """One exclusion-list line: the id, then the reason as a JSON string of printable ASCII
    (every control character, line or paragraph separator and '#' escaped), so no reason can
    split the line or start a comment."""
    if not _EXCLUDE_ID.fullmatch(sid):
        raise ValueError(f"{sid[:40]!r} is not a scan id")
    return f"{sid} " + json.dumps(str(reason), ensure_ascii=True).replace("#", "\\u0023").replace("\x7f", "\\u007f")


def read_exclude_list(path: str | Path) -> dict[str, str]:
    """Scan id -> reason from an exclusion list (UTF-8): one id and a reason per line, lines
    ending at '\\n' only (a CR, U+2028 or any other separator inside a line splits nothing),
    blank lines and '#' comments ignored; a reason written as a JSON string (what
    :func:`exclude_line` writes) is decoded. A malformed id or file is an error naming it."""
    out: dict[str, str] = {}
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (byte {e.start}); an exclusion list is UTF-8") from None
    except OSError as e:
        raise ValueError(f"{path}: unreadable ({e.strerror})") from None
    for n, line in enumerate(text.split("\n"), 1):
        line = line.removesuffix("\r").split("#", 1)[0].strip(" \t")
        if not line:
            continue
        sid, _, reason = line.partition(" ")
        if not _EXCLUDE_ID.fullmatch(sid):
            raise ValueError(f"{path}:{n}: {sid[:40]!r} is not a scan id")
        reason = reason.strip(" \t")
        if reason.startswith('"'):
            try:
                dec = json.loads(reason)
                reason = dec if isinstance(dec, str) else reason
            except ValueError:
                pass  # a hand-written reason that happens to start with a quote
        out[sid] = reason or "excluded"
    return out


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
                        "labelled_views": list(a["labelled_views"]),
                        "label_source": str(a.get("label_source", "")) or None, "layout": entry_layout(meta),
                        "rig": rig_id(meta.get("rig")),
                        "source_digest": str(a["source_digest"]), "packed_at": str(f.attrs["created"])}
                    m["rigs"][rig_id(meta.get("rig"))] = meta.get("rig")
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
         compression: str | None = None, repack_changed: bool = False,
         exclude: str | Path | None | bool = None, labels: str = "default") -> PackReport:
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
    - ``exclude``: exclusion list (:func:`read_exclude_list`); None = ``<renders_dir>/exclude.txt``
      when it exists, False = none. Listed scans are not packed, an
      already packed one is dropped from the manifest (its shard keeps the bytes, listed as
      ``superseded``), and the list is recorded in the manifest under ``excluded``.
    - ``labels``: default (labels_fused/ when present, else labels/) | fused | manual | auto;
      each scan's choice is its manifest entry's ``label_source``.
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
    if labels not in LABEL_CHOICES:
        raise ValueError(f"labels {labels!r}: expected one of {', '.join(LABEL_CHOICES)}")
    compression = compression or DEFAULT_COMPRESSION
    compression_kwargs(compression)  # fail early on a bad name
    prt = _parse_part(part)
    if exclude is None and default_exclude_path(renders_dir).is_file():
        exclude = default_exclude_path(renders_dir)
    legacy = legacy_exclude_note(renders_dir) if exclude is None else None
    excluded = read_exclude_list(exclude) if exclude else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    prefix = "shard" if prt is None else f"p{prt[0]:03d}of{prt[1]:03d}"
    mpath = out_dir / (INDEX_FILE if prt is None else f"index.{prefix}.json")
    report = PackReport(out_dir=out_dir, manifest=mpath)
    if legacy:
        report.notes.append(legacy)
    lock = out_dir / (".lock-index" if prt is None else f".lock-{prefix}")
    with flock(lock):
        m, known_other = _open_manifests(out_dir, mpath, prt, report)
        new_split, note = split_settings(val_ratio, seed, val_list, m["split"] or known_other.get("split"))
        if new_split is not None:
            m["split"] = new_split
        if note:
            report.notes.append(note)
        _recover(out_dir, prefix, m, known_other, report)
        if report.adopted or report.removed or new_split is not None or not mpath.is_file():
            write_manifest(mpath, m)
        if _apply_exclusions(m, excluded, exclude, report, renders_dir):
            write_manifest(mpath, m)
        todo = _plan(renders_dir, prt, m, known_other, passes, repack_changed, report, set(excluded), labels)
        _ShardSequence(out_dir, prefix, mpath, m, compression, target_shard_mb * 1e6, report).run(
            todo, passes, workers, progress, labels)
        if report.changed and not repack_changed:
            report.notes.append(f"{len(report.changed)} changed scans not repacked (use --repack-changed)")
    report.seconds = time.perf_counter() - t0
    return report


def _open_manifests(out_dir: Path, mpath: Path, prt, report: PackReport) -> tuple[dict, dict]:
    """This run's manifest (part manifests merged in first when packing without --part) and the
    other manifest whose scans count as packed (index.json for a part run)."""
    m = load_manifest(mpath)
    if prt is None:
        merge_locked(out_dir, m, report)
        return m, new_manifest()
    index = out_dir / INDEX_FILE
    return m, (load_manifest(index) if index.is_file() else new_manifest())


def _recover(out_dir: Path, prefix: str, m: dict, known_other: dict, report: PackReport) -> None:
    """Clean up after a killed run of this prefix: temp files go, finished shards are adopted."""
    for tmp in out_dir.glob(f".tmp-{prefix}-*"):
        tmp.unlink()  # we hold the lock of this prefix: any temp of it is a dead run's
        report.removed.append(tmp.name)
    _adopt_orphans(out_dir, prefix, m, known_other["shards"], report)


def _apply_exclusions(m: dict, excluded: dict[str, str], path, report: PackReport, renders_dir) -> bool:
    """Record this renders folder's exclusion list in the manifest; drop excluded scans packed by
    earlier runs. Each folder packed into the same shards keeps its own list (``lists``, by the
    folder's path); ``scans`` is their union, what ``hcdata verify`` prints. True when the
    manifest changed."""
    old = m.get("excluded") or {}
    lists = {k: v for k, v in (old.get("lists") or {}).items() if isinstance(v, dict)} if isinstance(old, dict) else {}
    key = str(Path(renders_dir).resolve())
    if excluded:
        lists[key] = {"file": str(path), "scans": dict(sorted(excluded.items()))}
    else:
        lists.pop(key, None)
    union: dict[str, str] = {}
    for rec in lists.values():
        union.update(rec.get("scans") or {})
    record = {"lists": dict(sorted(lists.items())), "scans": dict(sorted(union.items()))} if lists else {}
    changed = old != record or any(sid in m["scans"] for sid in excluded)
    m["excluded"] = record
    for sid, why in sorted(excluded.items()):
        if sid in m["scans"] and not id_clash(m["scans"][sid], renders_dir, sid):  # not another folder's
            supersede(m, sid)
            del m["scans"][sid]
            report.notes.append(f"excluded: {sid}: {why} (dropped from the manifest)")
        else:
            report.notes.append(f"excluded: {sid}: {why}")
    return changed


def _plan(renders_dir: Path, prt, m: dict, known_other: dict, passes, repack_changed: bool,
          report: PackReport, excluded: set[str] = frozenset(), labels: str = "default") -> list[Path]:
    """The scan folders to pack: finished, in this part, not excluded, and new or changed (when
    repacking)."""
    from hcdata.renders import scan_entry_problem

    todo: list[Path] = []
    for d in sorted(p for p in renders_dir.iterdir() if not p.name.startswith(".")):
        sid = d.name
        if (prt is not None and part_of(sid, prt[1]) != prt[0]) or sid in excluded:
            continue
        finished, why = scan_entry_problem(d)  # one unreadable folder or symlink loop: that scan alone
        if why:
            report.invalid.append((sid, f"{d}: {why}"))
            continue
        if not d.is_dir():
            continue
        if not finished:
            report.invalid.append((sid, "incomplete: no meta.json (not rendered, or rendering did not finish)"))
            continue
        entry = m["scans"].get(sid) or known_other["scans"].get(sid)
        clash = id_clash(entry, renders_dir, sid) if entry is not None else None
        if clash:  # another folder's scan of that id is packed: refused, never "changed"
            report.invalid.append((sid, clash))
            continue
        if entry is not None:
            try:
                with publish.scan_lock(d, "pack", shared=True):  # not while labels_fused/ is swapped
                    digest = source_digest(scan_sources(d, entry["passes"] if passes is None else passes, labels))
            except (ScanInvalid, fmt.FormatError, OSError) as e:
                report.invalid.append((sid, f"already packed, renders now invalid: {e}"))
                continue
            if digest == entry["source_digest"]:
                report.skipped.append(sid)
                continue
            report.changed.append(sid)
            if not repack_changed:
                continue
        todo.append(d)
    return todo


class _ShardSequence:
    """Writes the planned scans into new shards ``<prefix>-<seq>.h5``, one shard at a time.

    A finished shard is hashed in a thread while the next one is written (hashlib and h5py both
    release the GIL); it enters the manifest once hashed, in order. A kill in between leaves a
    renamed, unlisted shard: the next run adopts it.
    """

    def __init__(self, out_dir: Path, prefix: str, mpath: Path, m: dict, compression: str,
                 target_bytes: float, report: PackReport):
        self.out_dir, self.prefix, self.mpath, self.m = out_dir, prefix, mpath, m
        self.compression, self.target, self.report = compression, target_bytes, report
        seqs = [int(x.stem.rsplit("-", 1)[1]) for x in out_dir.glob(f"{prefix}-*.h5")]
        self.seq = max(seqs, default=-1) + 1
        self.writer: ShardWriter | None = None
        self.pending: list[LoadedScan] = []
        self.hashing: list[tuple[str, dict, list[dict], Future]] = []

    def run(self, todo: list[Path], passes, workers: int, progress: bool, labels: str = "default") -> None:
        def load(d: Path):
            try:
                with publish.scan_lock(d, "pack", shared=True):  # not while labels_fused/ is swapped
                    return load_scan_for_pack(d, passes, labels=labels)
            except ScanInvalid as e:
                return e
            except fmt.FormatError as e:  # busy for the whole wait: a fusion that does not end
                return ScanInvalid(str(e))
            except OSError as e:  # unreadable mid-run (permissions, a symlink loop): this scan alone
                return ScanInvalid(f"unreadable ({e})")

        report = self.report
        try:
            with ThreadPoolExecutor(max(1, workers)) as pool, ThreadPoolExecutor(1) as hasher, \
                    _progress(progress, len(todo)) as bar:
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
                        self._add(res, hasher)
                    self._register(block=False)
                    if bar:
                        bar.update(task, advance=1, description=f"pack {d.name}")
                if self.writer is not None:
                    self._close(hasher)
                self._register(block=True)
        except BaseException as e:
            tmp = self.writer.tmp.name if self.writer is not None else None
            if self.writer is not None:
                self.writer.abort()
            if is_disk_full(e):
                try:  # shards finished before the disk filled enter the manifest (else: adopted next run)
                    self._register(block=True)
                except Exception:  # noqa: BLE001 - the manifest write can fail on the same full disk
                    pass
                raise ShardError(f"{self.out_dir}: disk full while writing {tmp or self.mpath.name}: stopped; "
                                 f"{len(self.report.shards)} finished shards listed in {self.mpath.name}, "
                                 f"the unfinished one removed; free space and rerun to pack the rest") from None
            raise

    def _add(self, scan: LoadedScan, hasher: ThreadPoolExecutor) -> None:
        if self.writer is None:
            self.writer = ShardWriter(self.out_dir, f"{self.prefix}-{self.seq:05d}.h5", self.compression)
        self.writer.add(scan)
        self.pending.append(scan)
        if scan.body is None:
            from hcdata.scans.fitstate import meta_fit_refusal

            self.report.no_body.append(scan.scan_id)
            why = meta_fit_refusal(scan.meta)
            if why:
                self.report.fit_refused[scan.scan_id] = why
        if scan.labels is None or not ((scan.labels > 0) & (scan.labels != 255)).any():
            self.report.no_labels.append(scan.scan_id)
        self.report.bytes_in += scan.nbytes
        _hook("scan_written", scan_id=scan.scan_id, shard=self.writer.name, n=len(self.pending))
        if self.writer.size() >= self.target:
            self._close(hasher)

    def _close(self, hasher: ThreadPoolExecutor) -> None:
        w = self.writer
        info = w.finish(hash=False)
        _hook("shard_renamed", name=w.name, path=w.final)
        entries = [{"id": s.scan_id, "entry": scan_entry(s, w.name), "rig": s.meta.get("rig")}
                   for s in self.pending]
        self.hashing.append((w.name, info, entries, hasher.submit(sha256_file, w.final)))
        self.pending.clear()
        self.writer, self.seq = None, self.seq + 1

    def _register(self, block: bool) -> None:
        m, report = self.m, self.report
        while self.hashing and (block or self.hashing[0][3].done()):
            name, info, entries, fut = self.hashing.pop(0)
            info["sha256"] = fut.result()
            m["shards"][name] = info
            for e in entries:
                supersede(m, e["id"])
                m["rigs"][e["entry"]["rig"]] = e["rig"]
                m["scans"][e["id"]] = e["entry"]
                report.packed.append(e["id"])
            write_manifest(self.mpath, m)
            report.shards.append(name)
            report.bytes_out += info["size"]


def _progress(enabled: bool, total: int):
    if not enabled or total == 0:
        from contextlib import nullcontext

        return nullcontext(None)
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
