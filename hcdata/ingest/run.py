"""`hcdata ingest`: many capture frames -> renders entries, with workers, --part and resume.

Shares the render stage's machinery: one GL renderer per worker process, a tolerant process
pool (a killed worker fails its entry only), per-entry claims, failures.json.
"""
from __future__ import annotations

import os
import time
import traceback
from pathlib import Path

from hcdata import format as fmt
from hcdata.render.run import ScanResult, _one_line, _write_failures, is_done, select_part

from hcdata.render.guard import ScanBusy
from hcdata.scans import ScanError

from .entry import IngestOptions, ingest_entry
from .sources import CaptureFrame

_RENDERER = None


def _init(size: int, gl_threads: int | None = None) -> None:
    global _RENDERER
    if gl_threads:  # a pool worker: keep to its share of the cores (GL raster and PNG threads)
        os.environ["LP_NUM_THREADS"] = str(gl_threads)
        from . import entry

        entry.WRITER_THREADS = 1
    from hcdata.render.raster_gl import FaceIdRenderer

    _RENDERER = FaceIdRenderer(size, size)


def _guarded(args) -> ScanResult:
    frame, out_root, opts, force = args
    t0 = time.perf_counter()
    try:
        n, warnings = ingest_entry(frame, out_root, opts, _RENDERER, skip_done=not force)
        if n is None:  # another run finished it while this one was on its way
            return ScanResult(frame.scan_id, "skipped", "already ingested (by another run)")
        return ScanResult(frame.scan_id, "rendered", seconds=time.perf_counter() - t0, n_views=n,
                          warnings=warnings)
    except ScanBusy:  # another run holds the claim: not touched, not a failure of the input
        return ScanResult(frame.scan_id, "busy", "another process is ingesting this entry right now; "
                          "not touched (rerun when it has finished to check it)", time.perf_counter() - t0)
    except Exception as e:  # one bad frame never stops the others
        if fmt.is_disk_full(e):
            return ScanResult(frame.scan_id, "failed", f"disk full: {fmt.with_path(e, out_root)}",
                              time.perf_counter() - t0, fatal=True)
        reason = str(e).strip().splitlines()[0] if isinstance(e, ScanError) and str(e).strip() else _one_line(e)
        return ScanResult(frame.scan_id, "failed", reason, time.perf_counter() - t0,
                          warnings=[traceback.format_exc(limit=3)])


def _died(args) -> ScanResult:
    return ScanResult(args[0].scan_id, "failed", "the worker process ingesting it died (killed by the OS)")


def ingest_all(frames: list[CaptureFrame], out_root: Path, opts: IngestOptions, workers: int = 1,
               part: tuple[int, int] | None = None, force: bool = False, on_result=None) -> list[ScanResult]:
    """Ingest every frame of this part not yet finished (all with ``force``); one result each:
    ``rendered``, ``skipped`` (finished before, or by another run meanwhile), ``failed`` (in
    failures.json) or ``busy`` (another run holds the entry's claim right now)."""
    frames = select_part(frames, part)
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    results, todo = [], []
    for f in frames:
        if f.error is not None:  # a capture folder that could not be read fails alone
            results.append(ScanResult(f.scan_id, "failed", f.error_line))
        elif not force and is_done(out_root, f.scan_id):  # checked again under the entry's claim
            results.append(ScanResult(f.scan_id, "skipped", "already ingested"))
        else:
            todo.append(f)
    total = len(frames)
    if on_result:
        for k, r in enumerate(results):
            on_result(r, k + 1, total)
    from hcdata.render.pool import run_tasks

    tasks = [(f, out_root, opts, force) for f in todo]
    results, fatal = run_tasks(_guarded, tasks, workers, _init, (opts.size,), _died,
                               lambda: _RENDERER.close(), on_result, results, total)
    _write_failures(out_root, frames, results)
    if fatal is not None:
        raise OSError(f"{fatal.reason}; stopped (a rerun skips finished entries)")
    return results
