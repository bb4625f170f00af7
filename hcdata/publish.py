"""One way to write a derived folder (``labels_fused/``, a report) and files inside a scan folder.

    with scan_lock(scan_dir, "labels fuse"):          # writers of one scan take turns
        with publishing(scan_dir, "labels_fused") as tmp:
            ...write every file into tmp...
        # tmp has replaced scan_dir/labels_fused in one step (or nothing changed on error)

- **Lock**: ``<folder>/.hcdata.lock``, an ``fcntl.flock`` held for the whole run of a writer;
  a second writer waits for it (``timeout`` seconds, then :class:`BusyError`, one line).
  The kernel drops the lock when the holder dies, kill -9 included.
- **Temp**: ``<folder>/.tmp-<name>-<pid>-<random>/``, unique per run, so two runs never share
  (or delete) one temp folder.
- **Swap**: :func:`hcdata.format.publish_dir`: an atomic exchange of the two folders
  (``renameat2(RENAME_EXCHANGE)``), so ``<name>/`` is never missing, not even for a moment;
  where the file system cannot exchange, two renames through ``.old-<name>-<pid>-<random>/``.
- **Sweep**: a writer holding the lock first removes every ``.tmp-<name>-*`` and
  ``.old-<name>-*`` left by a killed run, and puts a ``.old-`` folder back when a kill
  between the two renames of the fallback left ``<name>/`` missing.
- **Symlinks**: :func:`inside` refuses a path that leaves the folder through a symlink.
(docs/format.md, "Derived folders and locks".)
"""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from . import format as fmt

LOCK_FILE = ".hcdata.lock"
TMP_PREFIX = ".tmp-"
OLD_PREFIX = ".old-"
DEFAULT_TIMEOUT_S = 600.0


class BusyError(fmt.FormatError):
    """Another writer holds the folder's lock (one line naming the folder)."""


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


_held = threading.local()  # folders whose lock this thread holds (a holder may read its own folder)


@contextmanager
def scan_lock(folder: str | Path, what: str = "hcdata", timeout: float | None = DEFAULT_TIMEOUT_S,
              shared: bool = False) -> Iterator[Path]:
    """Hold ``<folder>/.hcdata.lock`` for the block: exclusive for a writer, ``shared`` for a
    reader that must not see a set half swapped (readers share; a writer waits for them and they
    for it). Waits up to ``timeout`` seconds (None: for ever, 0: not at all), then raises
    BusyError. Re-entrant within a thread. A reader that cannot create the lock file (a
    read-only folder) reads without it."""
    folder = Path(folder)
    path = folder / LOCK_FILE
    key = os.path.realpath(folder)
    held = _held.__dict__.setdefault("folders", {})
    if key in held:
        held[key] += 1
        try:
            yield path
        finally:
            held[key] -= 1
        return
    try:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666 & ~fmt.UMASK)
        except PermissionError:  # another user's lock file: flock needs no write access
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as e:
        if shared:
            yield path
            return
        raise fmt.FormatError(f"{path}: cannot open the lock file ({e.strerror})") from None
    try:
        t0 = time.monotonic()
        while True:
            try:
                fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
                break
            except OSError as e:
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise fmt.FormatError(f"{path}: cannot lock ({e.strerror})") from None
            if timeout is not None and time.monotonic() - t0 >= timeout:
                raise BusyError(f"{folder}: busy: another writer{_holder(path)} holds {LOCK_FILE} "
                                f"(waited {timeout:.0f} s for {what}); try again when it has finished")
            time.sleep(0.05)
        if not shared:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            except OSError:
                pass  # read-only descriptor: the lock holds, the pid is only for messages
        held[key] = 1
        try:
            yield path
        finally:
            del held[key]
    finally:
        os.close(fd)  # closing the only descriptor releases the flock


def sweep(folder: str | Path, name: str) -> list[Path]:
    """Remove leftovers of killed runs for ``<folder>/<name>`` (call it holding the lock): put a
    ``.old-<name>-*`` back when ``<name>`` is missing, then delete every ``.tmp-<name>-*`` and
    ``.old-<name>-*``. Returns what was removed."""
    folder = Path(folder)
    final = folder / name
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return []
    olds = sorted((e for e in entries if e.name.startswith(f"{OLD_PREFIX}{name}-") and e.is_dir(follow_symlinks=False)),
                  key=lambda e: e.stat(follow_symlinks=False).st_mtime_ns)
    if olds and not os.path.lexists(final):
        os.replace(olds[-1].path, final)  # the fallback swap died between its two renames
        olds = olds[:-1]
    removed = []
    for e in entries:
        if e.name.startswith((f"{TMP_PREFIX}{name}-", f"{OLD_PREFIX}{name}-")) and os.path.lexists(e.path):
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path, ignore_errors=True)
            else:
                os.unlink(e.path)
            removed.append(Path(e.path))
    return removed


def new_temp(folder: str | Path, name: str) -> Path:
    """A fresh ``<folder>/.tmp-<name>-<pid>-<random>/`` (mode from the umask, like the outputs)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{name}-{os.getpid()}-", dir=folder))
    os.chmod(tmp, 0o777 & ~fmt.UMASK)
    return tmp


@contextmanager
def publishing(folder: str | Path, name: str) -> Iterator[Path]:
    """Write ``<folder>/<name>`` whole: yields a unique temp folder; when the block ends without
    an error the temp replaces ``<name>`` in one step, else it is removed and ``<name>`` stays as
    it was. Hold :func:`scan_lock` on ``folder`` around it (the sweep assumes one writer)."""
    folder = Path(folder)
    inside(folder, folder / name)
    sweep(folder, name)
    tmp = new_temp(folder, name)
    try:
        yield tmp
        fmt.publish_dir(tmp, folder / name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def inside(root: str | Path, path: str | Path) -> Path:
    """``path`` if it stays inside ``root`` once symlinks are followed, else FormatError: a write
    must never follow a symlink (``annotation/`` -> elsewhere) out of the scan folder."""
    root, path = Path(root), Path(path)
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root:
        link = next((p for p in [path, *path.parents] if p.is_symlink()), path)
        raise fmt.FormatError(f"{link}: a symlink out of {root} (to {os.path.realpath(link)}); "
                              "refusing to write there")
    return path


def recover(folder: str | Path, name: str) -> bool:
    """For readers: when ``<folder>/<name>`` is missing but a killed fallback swap left its
    ``.old-<name>-*``, put it back (only when no writer holds the lock: a live writer finishes
    its own swap). True when something was put back."""
    folder = Path(folder)
    if os.path.lexists(folder / name):
        return False
    try:
        if not any(e.name.startswith(f"{OLD_PREFIX}{name}-") for e in os.scandir(folder)):
            return False
        with scan_lock(folder, "recovery", timeout=0):
            sweep(folder, name)
    except (OSError, fmt.FormatError):  # busy, read-only, gone: leave it to the next writer
        return False
    return os.path.lexists(folder / name)
