"""`hcdata report`: collect the rows, flag them, plot, write ``<out>/index.html``.

    result = build_report("renders", "report", shards="shards")
    result.page, result.rows, result.problems

Writes ``<out>/index.html`` (atomically), ``<out>/thumbs/<id>.png``, ``<out>/cache/<id>.json``
(per-scan rows, reused while the scan's files are unchanged) and, with ``sheets=True``,
``<out>/sheets/<id>.png`` (every view's contact sheet).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from hcdata import format as fmt
from hcdata import publish
from hcdata.shards.manifest import DEFAULT_SEED, DEFAULT_VAL_RATIO, hash_split
from hcdata.shards.pack import default_exclude_path, legacy_exclude_note, read_exclude_list

from . import plots
from .collect import collect, shard_info
from .flags import FLAGS, duplicate_groups, flag_row
from .html import render_page


@dataclass
class ReportResult:
    page: Path
    rows: list[dict]
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def flag_counts(self) -> dict[str, int]:
        c = Counter(f for r in self.rows for f, _ in r.get("flags", []))
        return {f: c[f] for f in FLAGS}


def _sheets(rows: list[dict], renders: Path, out_dir: Path, make: bool) -> dict[str, Path]:
    """Scan id -> full contact sheet: renders/<id>/preview.png when it exists, else (make=True)
    <out>/sheets/<id>.png, re-made when meta.json is newer."""
    from hcdata.render.preview import write_preview

    out = {}
    for r in rows:
        if r["status"] != "rendered":
            continue
        own = renders / r["id"] / "preview.png"
        if own.is_file():
            out[r["id"]] = own
        elif make:
            p = out_dir / "sheets" / f"{r['id']}.png"
            meta = renders / r["id"] / fmt.META_FILE
            if not p.is_file() or p.stat().st_mtime_ns < meta.stat().st_mtime_ns:
                write_preview(renders / r["id"], p, all_views=True, cell=96)
            out[r["id"]] = p
    return out


def build_report(renders: str | Path, out_dir: str | Path, shards: str | Path | None = None,
                 workers: int = 2, sheets: bool = False, exclude: str | Path | None = None) -> ReportResult:
    t0 = time.perf_counter()
    renders, out_dir = Path(renders), Path(out_dir)
    if not renders.is_dir():
        raise FileNotFoundError(f"{renders}: no such renders folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    with publish.scan_lock(out_dir, "report"):  # two reports into one folder take turns
        return _build(t0, renders, out_dir, shards, workers, sheets, exclude)


def _build(t0, renders: Path, out_dir: Path, shards, workers: int, sheets: bool, exclude) -> ReportResult:
    rows, problems = collect(renders, out_dir, workers)
    if exclude is None and (note := legacy_exclude_note(renders)):
        problems.append(note)
    split_of, shard_excl, split = shard_info(Path(shards) if shards else None)
    split = split or {"method": "hash", "val_ratio": DEFAULT_VAL_RATIO, "seed": DEFAULT_SEED}
    val_ids = set(split.get("val_ids", ()))
    for r in rows:
        info = split_of.get(r["id"])
        if info:
            r.update(split=info["split"], shard=info["shard"])
        else:  # not packed: the split pack would give it (the manifest's settings, else its defaults)
            r["shard"] = None
            r["split"] = (("val" if r["id"] in val_ids else "train") if split.get("method") == "list"
                          else hash_split(r["id"], split.get("val_ratio", DEFAULT_VAL_RATIO),
                                          split.get("seed", DEFAULT_SEED)))
    dup = duplicate_groups(rows)
    for r in rows:
        r["flags"] = flag_row(r, dup)
    exclude = Path(exclude) if exclude else default_exclude_path(renders)
    excluded = dict((shard_excl or {}).get("scans", {}))
    if exclude.is_file():
        excluded.update(read_exclude_list(exclude))
    ctx = {"out_dir": out_dir, "renders": renders, "excluded": excluded, "problems": problems,
           "sheets": _sheets(rows, renders, out_dir, sheets),
           "summary": {"scans": len(rows), "rendered": sum(r["status"] == "rendered" for r in rows),
                       "flagged": sum(bool(r["flags"]) for r in rows), "excluded": len(excluded),
                       "shards": str(shards) if shards else "not given (split = pack's default hash)"}}
    figs = [(title, fn(rows)) for title, fn in plots.PLOTS]
    page = out_dir / "index.html"
    fmt.atomic_write_bytes(page, render_page(rows, figs, ctx).encode())
    return ReportResult(page=page, rows=rows, problems=problems, seconds=time.perf_counter() - t0)
