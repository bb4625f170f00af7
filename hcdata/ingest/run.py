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


# An entry another run holds is left for the end of this run, then waited for this long: it is
# then finished (skipped), or failed or killed over there (ingested here), or still held (busy).
BUSY_WAIT_S = 600.0


def _guarded(args) -> ScanResult:
    frame, out_root, opts, force, wait_s = args
    t0 = time.perf_counter()
    while True:
        try:
            return _attempt(frame, out_root, opts, force, t0)
        except ScanBusy:  # another run holds the claim: not touched, not a failure of the input
            if time.perf_counter() - t0 >= wait_s:
                waited = f" (waited {wait_s:g} s)" if wait_s else ""
                return ScanResult(frame.scan_id, "busy", f"another process is ingesting this entry{waited}; "
                                  "not touched (rerun when it has finished to check it)", time.perf_counter() - t0)
            time.sleep(0.2)


def _attempt(frame, out_root, opts, force, t0) -> ScanResult:
    try:
        n, warnings = ingest_entry(frame, out_root, opts, _RENDERER, skip_done=not force)
        if n is None:  # another run finished it while this one was on its way
            return ScanResult(frame.scan_id, "skipped", "already ingested (by another run)")
        return ScanResult(frame.scan_id, "rendered", seconds=time.perf_counter() - t0, n_views=n,
                          warnings=warnings)
    except ScanBusy:
        raise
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
    failures.json) or ``busy`` (another run held the entry's claim all along). An entry held by
    another run is put back until the rest is done, then waited for (BUSY_WAIT_S): finished
    there, it is skipped here; failed or killed there, it is ingested here."""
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
    count, second_pass = [0], [False]

    def report(r, *_) -> None:  # an entry held elsewhere is reported after the second pass only
        if r.status == "busy" and not second_pass[0]:
            return
        count[0] += 1
        if on_result:
            on_result(r, count[0], total)

    for r in results:
        report(r)
    from hcdata.render.pool import run_tasks

    def run(batch, wait_s):
        return run_tasks(_guarded, [(f, out_root, opts, force, wait_s) for f in batch], workers, _init,
                         (opts.size,), _died, lambda: _RENDERER.close(), report, [], total)

    first, fatal = run(todo, 0.0)  # an entry another run holds is not waited for now ...
    held = [r for r in first if r.status == "busy"]
    results += [r for r in first if r.status != "busy"]
    second_pass[0] = True
    if fatal is None and held:  # ... but once everything else is done
        by_id = {f.scan_id: f for f in todo}
        later, fatal = run([by_id[r.scan_id] for r in held], BUSY_WAIT_S)
        results += later
    elif held:  # stopped: still busy, reported now
        for r in held:
            results.append(r)
            report(r)
    _write_failures(out_root, frames, results)
    if fatal is not None:
        raise OSError(f"{fatal.reason}; stopped (a rerun skips finished entries)")
    return results
