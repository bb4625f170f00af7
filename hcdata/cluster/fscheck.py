"""Do the locks the stages take hold in a folder? (docs/cluster.md, "Shared filesystems")

Every writer lock of the toolkit is an ``fcntl.flock`` (publish.py, render/guard.py,
shards/manifest.py), and HDF5 >= 1.10 locks the shard files it opens. On one machine both
always work. On a cluster's shared filesystem they may not:

- the filesystem has no flock at all (Lustre mounted ``noflock``, or a client whose default is
  no flock): flock fails with ENOSYS -- found by a probe;
- flock succeeds but does not exclude a second open file description -- found by a probe;
- flock works on this node only (NFS ``local_lock=flock|all`` or ``nolock``, Lustre
  ``localflock``): two nodes both get the "exclusive" lock and race. No probe from one node can
  see that, so the mount's type and options are read from /proc/self/mountinfo.

:func:`check_folder` returns the problems as one line each (empty: the locks hold);
``hcdata cluster check-fs`` and every generated task script run it before any work.
"""
from __future__ import annotations

import errno
import fcntl
import os
import secrets
import socket
from dataclasses import dataclass
from pathlib import Path

PROBE = ".hcdata-lock-probe"  # + host, pid, random: tasks of an array probe the same folder at once
NODE_LOCAL = "works on one node only, so tasks on two nodes would race"


@dataclass(frozen=True)
class Mount:
    point: str
    fstype: str
    options: frozenset


def _unescape(s: str) -> str:  # mountinfo escapes space, tab, newline, backslash as \ooo
    return s.encode().decode("unicode_escape") if "\\" in s else s


def parse_mountinfo(text: str) -> list[Mount]:
    """Mounts from /proc/self/mountinfo text: mount point, fs type, mount + super options."""
    out = []
    for line in text.splitlines():
        left, sep, right = line.partition(" - ")
        a, b = left.split(), right.split()
        if not sep or len(a) < 6 or len(b) < 2:
            continue
        opts = set(a[5].split(","))
        if len(b) >= 3:
            opts |= set(b[2].split(","))
        out.append(Mount(_unescape(a[4]), b[0], frozenset(opts)))
    return out


def mount_of(path: Path, mounts: list[Mount]) -> Mount | None:
    """The mount holding ``path`` (longest mount point that is a prefix; the last one wins)."""
    p = os.path.realpath(path)
    best = None
    for m in mounts:
        mp = m.point.rstrip("/") or "/"
        if p == mp or p.startswith(mp + "/") or mp == "/":
            if best is None or len(mp) >= len(best.point.rstrip("/") or "/"):
                best = m
    return best


def mount_problem(m: Mount | None) -> str | None:
    """Why flock on this mount is not cluster-wide, or None (what holds: docs/cluster.md)."""
    if m is None:
        return None
    opt = {o.split("=", 1)[0]: (o.split("=", 1)[1] if "=" in o else "") for o in m.options}
    if m.fstype.startswith("nfs"):
        if "nolock" in opt:
            return f"NFS mounted with nolock: flock {NODE_LOCAL}"
        if opt.get("local_lock") in ("flock", "all"):
            return f"NFS mounted with local_lock={opt['local_lock']}: flock {NODE_LOCAL}"
        return None
    if m.fstype == "lustre":
        if "localflock" in opt:
            return f"Lustre mounted with localflock: flock {NODE_LOCAL} (mount with -o flock)"
        # noflock (or a client whose default is no flock): flock fails, which the probe finds
    return None


def probe_name(suffix: str = "") -> str:
    """A probe file name of this process's own: two tasks probing one folder never share it."""
    host = "".join(c for c in socket.gethostname() if c.isalnum() or c in "-_.")[:40]
    return f"{PROBE}-{host}-{os.getpid()}-{secrets.token_hex(4)}{suffix}"


def probe_flock(folder: Path) -> str | None:
    """Take an exclusive flock on a probe file in ``folder``, then try a second open file
    description on it: it must be refused. None when that holds, else why not."""
    probe = Path(folder) / probe_name()
    try:
        fd1 = os.open(probe, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        return f"cannot create a probe file ({e.strerror})"
    fd2 = -1
    try:
        try:
            fcntl.flock(fd1, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            name = errno.errorcode.get(e.errno, str(e.errno))
            return f"flock does not work here ({name}: {e.strerror})"
        fd2 = os.open(probe, os.O_RDWR)
        try:
            fcntl.flock(fd2, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return None  # refused, as a lock must be
        except OSError as e:
            return f"flock misbehaves here ({e.strerror})"
        return "flock does not exclude a second open file: the locks would not hold"
    finally:
        for fd in (fd2, fd1):
            if fd >= 0:
                os.close(fd)
        try:
            probe.unlink()
        except OSError:
            pass


def probe_hdf5(folder: Path) -> str | None:
    """Open a probe HDF5 file for writing in ``folder`` with HDF5's own file locking (as pack
    and the trainer do): None when it opens, else why not. HDF5_USE_FILE_LOCKING=FALSE or
    BEST_EFFORT turns HDF5's lock off or makes its failure silent: then only our flock guards
    writers (which is enough for pack; docs/cluster.md)."""
    try:
        import h5py
    except ImportError:
        return None
    probe = Path(folder) / probe_name(".h5")
    try:
        with h5py.File(probe, "w"):
            pass
        with h5py.File(probe, "r"):
            pass
    except OSError as e:
        msg = " ".join(str(e).split())
        # only probed once flock passed: our locks hold, and shards are written once under a
        # temp name and never opened for writing again, so HDF5's own lock guards nothing of ours
        return (f"HDF5 cannot lock files here ({msg}); flock works, so HDF5_USE_FILE_LOCKING=FALSE "
                f"is safe for hcdata (docs/cluster.md)")
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    return None


def read_mounts() -> list[Mount]:
    try:
        return parse_mountinfo(Path("/proc/self/mountinfo").read_text())
    except OSError:
        return []


def check_folder(folder: Path, hdf5: bool = False, mounts: list[Mount] | None = None) -> list[str]:
    """Problems of ``folder`` for the stages' locks, one line each naming the folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return [f"{folder}: not a folder"]
    out = []
    why = mount_problem(mount_of(folder, read_mounts() if mounts is None else mounts))
    if why:
        out.append(f"{folder}: {why}")
    why = probe_flock(folder)
    if why:
        out.append(f"{folder}: {why}")
    if hdf5 and not out:
        why = probe_hdf5(folder)
        if why:
            out.append(f"{folder}: {why}")
    return out
