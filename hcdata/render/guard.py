"""Guards that keep two renders of one scan from publishing a half-written folder.

- :func:`scan_claim`: an exclusive, non-blocking ``fcntl`` lock per scan (``<out>/.lock-<id>``,
  removed on release), held while the scan renders; a second process gets :class:`ScanBusy` instead of sharing the
  temp folder. The kernel drops the lock when its process dies, so a killed run never blocks.
- :func:`dead_temps`: this scan's temp folders from dead runs: an escaped glob (``scan[1]``
  is a literal name) and an exact ``.tmp-<id>-<pid>`` match (``a`` never takes ``a-1``'s).
- :func:`check_complete`: every pass has an image per view, before meta.json and the rename.
"""
from __future__ import annotations

import contextlib
import fcntl
import glob
import os
import re
from pathlib import Path

from hcdata import format as fmt


class ScanBusy(RuntimeError):
    """Another process is rendering this scan into the same folder right now."""


@contextlib.contextmanager
def _lock_file(path: Path, wait: bool, busy_message: str = ""):
    """flock on ``path``, removed again on release. The inode check makes the removal safe: a
    process that opened the file before it was unlinked sees it gone and tries again."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            raise ScanBusy(busy_message) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        try:
            os.unlink(path)
        finally:
            os.close(fd)  # releases the lock


def scan_claim(out_root: Path, scan_id: str):
    """Exclusive, non-blocking claim of one scan of ``out_root``; ScanBusy when held elsewhere."""
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    path = out_root / f".lock-{scan_id}"
    return _lock_file(path, wait=False, busy_message=(
        f"{out_root / scan_id}: another process is rendering this scan (holds {path.name}); "
        f"not touched, rerun later to pick it up"))


def waiting_lock(path: Path):
    """An exclusive lock that waits its turn (short critical sections: failures.json)."""
    return _lock_file(Path(path), wait=True)


def dead_temps(out_root: Path, scan_id: str) -> list[Path]:
    exact = re.compile(rf"\.tmp-{re.escape(scan_id)}-\d+")
    return [Path(p) for p in glob.glob(os.path.join(glob.escape(str(out_root)), f".tmp-{glob.escape(scan_id)}-*"))
            if exact.fullmatch(Path(p).name)]


def check_complete(tmp: Path, passes, views: list[str]) -> None:
    """Raise unless ``tmp`` holds a non-empty PNG for every pass and view."""
    missing = [f"{p}/{v}.png" for p in passes for v in views
               if not (fmt.pass_path(tmp, p, v).is_file() and fmt.pass_path(tmp, p, v).stat().st_size > 0)]
    if missing:
        raise RuntimeError(f"{tmp}: incomplete render, {len(missing)} of {len(passes) * len(views)} images "
                           f"missing (e.g. {missing[0]}): not published")
