"""Issue 21, reproductions 1-5: label fusion under faults (concurrent runs, partial sets, damaged
surface.npz and face_id files, kill -9 at any point of the publish). Renders: three synthetic
scans at 64² (conftest.rendered64)."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from hcdata import format as fmt
from hcdata.cli import app

SID = "synth_000_000"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def R(rendered64, tmp_path) -> Path:
    out = tmp_path / "R"
    shutil.copytree(rendered64, out)
    return out


def _views(scan_dir: Path) -> list[str]:
    import json

    return [c["name"] for c in json.loads((scan_dir / fmt.META_FILE).read_text())["cameras"]]


def _leftovers(scan_dir: Path) -> list[str]:
    return sorted(p.name for p in scan_dir.iterdir() if p.name.startswith((".tmp-", ".old-")))


def _fused_ok(scan_dir: Path) -> None:
    d = scan_dir / fmt.FUSED_LABELS_DIR
    assert sorted(p.stem for p in d.glob("*.png")) == sorted(_views(scan_dir))
    for p in d.glob("*.png"):
        img = fmt.read_png(p)
        assert img.dtype == np.uint8 and img.shape == (64, 64)


def _one_line_failure(result, *needles: str) -> str:
    out = result.output
    assert "Traceback" not in out, out
    lines = [ln for ln in out.splitlines() if "FAILED" in ln]
    assert len(lines) == 1, out
    for n in needles:
        assert n in lines[0], out
    return lines[0]


# ---------------------------------------------------------------- 1. concurrent fuse
def test_concurrent_fuse_runs_take_turns_and_publish_whole_sets(R, monkeypatch):
    """Three fusions of one scan at once (writes slowed so that they overlap): each one either
    publishes a whole set or says the scan is busy; the set is complete, nothing is left over.
    On main they shared one .tmp-labels_fused and deleted it under each other."""
    from hcdata.labels import fuse

    real = fmt.write_png

    def slow(path, img):
        time.sleep(0.004)
        real(path, img)

    monkeypatch.setattr(fmt, "write_png", slow)
    errors: list[BaseException] = []

    def run():
        try:
            fuse.fuse_scan(R / SID, consistency=False)
        except BaseException as e:  # noqa: BLE001 - collected and checked below
            errors.append(e)

    threads = [threading.Thread(target=run) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    _fused_ok(R / SID)
    assert _leftovers(R / SID) == []


def _in_thread(fn):
    out = []

    def run():
        try:
            out.append(fn())
        except BaseException as e:  # noqa: BLE001 - returned to the test
            out.append(e)

    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    return out[0]


def _try_lock(folder, shared=False):
    from hcdata import publish

    def take():
        with publish.scan_lock(folder, "labels fuse", timeout=0, shared=shared):
            return "locked"
    return _in_thread(take)


def test_a_busy_scan_is_said_in_one_line(R):
    from hcdata import publish

    with publish.scan_lock(R / SID, "test"):
        e = _try_lock(R / SID)
        assert isinstance(e, publish.BusyError)
        assert re.search(r"busy: another writer \(pid \d+\) holds \.hcdata\.lock", str(e)) and "\n" not in str(e)
        assert isinstance(_try_lock(R / SID, shared=True), publish.BusyError)  # readers wait too
    assert _try_lock(R / SID) == "locked"


# ---------------------------------------------------------------- 2. partial fused set
def test_partial_fused_set_is_refused_by_pack_and_verify(R, tmp_path):
    from hcdata.labels.fuse import fuse_scan
    from hcdata.shards import read_index
    from hcdata.shards.pack import pack
    from hcdata.shards.verify import verify

    fuse_scan(R / SID, consistency=False)
    for v in _views(R / SID)[:8]:
        (R / SID / fmt.FUSED_LABELS_DIR / f"{v}.png").unlink()
    for choice in ("fused", "default"):
        out = tmp_path / f"P-{choice}"
        rep = pack(R, out, progress=False, labels=choice)
        assert SID not in read_index(out)["scans"]
        why = dict(rep.invalid)[SID]
        assert "incomplete label set: 8 of 36 views have no map" in why and "\n" not in why
    # verify: a shard whose scan claims a fused set but lacks views is a problem
    fuse_scan(R / SID, consistency=False)
    out = tmp_path / "P"
    pack(R, out, progress=False, labels="fused")
    assert [str(p) for p in verify(out)] == []
    shard = out / read_index(out)["scans"][SID]["shard"]
    with h5py.File(shard, "r+") as f:
        g = f["scans"][SID]
        lv = list(g.attrs["labelled_views"])[:28]
        g.attrs["labelled_views"] = lv
    assert any("label_source fused but 28 of 36 views labelled" in str(p) for p in verify(out))


def test_fuse_checks_the_set_it_publishes(R, monkeypatch):
    """The contract is checked in fuse too: a set missing a view is never published."""
    from hcdata.labels import fuse
    from hcdata.labels.surface import LabelsError

    fuse.fuse_scan(R / SID, consistency=False)
    before = {p.name: p.read_bytes() for p in (R / SID / fmt.FUSED_LABELS_DIR).iterdir()}
    real = fmt.write_png
    monkeypatch.setattr(fmt, "write_png", lambda p, img: None if Path(p).stem == "face_011" else real(p, img))
    with pytest.raises(LabelsError, match="incomplete label set: 1 of 36"):
        fuse.fuse_scan(R / SID, consistency=False)
    assert {p.name: p.read_bytes() for p in (R / SID / fmt.FUSED_LABELS_DIR).iterdir()} == before
    assert _leftovers(R / SID) == []


# ---------------------------------------------------------------- 3. damaged surface.npz
def _damage_surface(path: Path, how: str) -> None:
    if how == "empty":
        path.write_bytes(b"")
    elif how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "no faces":
        np.savez(path, triangles=np.zeros((4, 3), np.int32))
    elif how == "object array":
        with open(path, "wb") as f:
            np.savez(f, faces=np.array([[0, 1, 2], None], dtype=object))
    elif how == "float faces":
        np.savez(path, faces=np.zeros((4, 3), np.float32))


@pytest.mark.parametrize("how", ["empty", "truncated", "no faces", "object array", "float faces"])
def test_damaged_surface_npz_is_one_line_and_the_other_scans_are_fused(R, how):
    _damage_surface(R / SID / fmt.SURFACE_FILE, how)
    res = CliRunner().invoke(app, ["labels", "fuse", str(R), "--max-pixels", "200"])
    assert res.exit_code == 1, res.output
    _one_line_failure(res, SID, "surface.npz")
    for other in ("synth_000_001", "synth_000_002"):
        _fused_ok(R / other)


# ---------------------------------------------------------------- 4. bad face_id PNG
def test_single_channel_face_id_is_one_line(R):
    p = R / SID / "face_id" / "full_000.png"
    cv2.imwrite(str(p), np.zeros((64, 64), np.uint8))
    res = CliRunner().invoke(app, ["labels", "fuse", str(R), "--scan", SID])
    assert res.exit_code == 1
    line = _one_line_failure(res, "face_id/full_000.png", "expected uint8[64, 64, 3]")
    assert "IndexError" not in line
    assert not (R / SID / fmt.FUSED_LABELS_DIR).exists()


# ---------------------------------------------------------------- 5. kill -9 during fuse
_KILLER = textwrap.dedent("""
    import os, shutil, sys
    from pathlib import Path
    from hcdata import format as fmt
    from hcdata.labels.fuse import fuse_scan
    mode, scan = sys.argv[1], Path(sys.argv[2])
    if mode == "between-renames":  # the fallback swap (no renameat2), killed between its renames
        fmt._RENAMEAT2 = False
        fmt.SWAP_HOOK = lambda old: os._exit(9)
        real = os.replace
        def replace(a, b):  # main's publish_dir: die after the first rename of the old folder
            real(a, b)
            if Path(a).name == "labels_fused":
                os._exit(9)
        os.replace = replace
    elif mode == "cleanup":  # killed while removing the previous set
        real = shutil.rmtree
        def rmtree(p, *a, **k):
            if os.path.exists(p) and Path(p).name.startswith((".old-", ".tmp-")):
                os._exit(9)
            return real(p, *a, **k)
        shutil.rmtree = rmtree
    fuse_scan(scan, consistency=False)
""")


def _run_killer(mode: str, scan: Path) -> int:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", _KILLER, mode, str(scan)], env=env, timeout=120).returncode


@pytest.mark.parametrize("mode", ["between-renames", "cleanup"])
def test_kill_during_the_swap_never_loses_the_set_and_is_swept(R, tmp_path, mode):
    from hcdata.labels.fuse import fuse_scan
    from hcdata.shards import read_index
    from hcdata.shards.pack import pack

    fuse_scan(R / SID, consistency=False)
    assert _run_killer(mode, R / SID) == 9
    rep = pack(R, tmp_path / "P", progress=False)  # a reader right after the kill
    assert SID in read_index(tmp_path / "P")["scans"], rep.invalid
    assert read_index(tmp_path / "P")["scans"][SID]["label_source"] == "fused"
    fuse_scan(R / SID, consistency=False)  # the next run sweeps what the kill left
    _fused_ok(R / SID)
    assert _leftovers(R / SID) == []


def test_kill_9_at_random_moments_of_fuse(R):
    """Real kill -9 of `hcdata labels fuse` at staggered moments (bounded: 4 kills): whenever
    labels_fused/ exists it is whole, and one clean run leaves no temp or .old- folder."""
    from hcdata.labels.fuse import fuse_scan

    fuse_scan(R / SID, consistency=False)
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "hcdata", "labels", "fuse", str(R), "--scan", SID, "--max-pixels", "100"]
    t_full = time.perf_counter()
    subprocess.run(cmd, env=env, capture_output=True, timeout=120)
    t_full = time.perf_counter() - t_full
    for k in range(4):
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(t_full * (0.55 + 0.13 * k))
        p.send_signal(signal.SIGKILL)
        p.wait(30)
        _fused_ok(R / SID)
    fuse_scan(R / SID, consistency=False)
    _fused_ok(R / SID)
    assert _leftovers(R / SID) == []


# ---------------------------------------------------------------- 11. symlinked annotation/
def test_fuse_and_score_do_not_write_through_a_symlinked_annotation_folder(R, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (R / SID / "annotation").symlink_to(outside)
    for cmd in (["labels", "fuse", str(R), "--scan", SID], ["labels", "score", str(R), "--scan", SID]):
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 1, res.output
        _one_line_failure(res, "annotation", "a symlink out of")
    assert list(outside.iterdir()) == []
    assert not (R / SID / fmt.FUSED_LABELS_DIR).exists()


def test_readers_wait_for_a_writer_and_never_read_half_a_swap(R):
    """pack and hcdata labels read a label folder under the shared lock: while a writer holds
    the scan (a fusion being published) they wait, then read the whole new set."""
    from hcdata import publish
    from hcdata.labels.fuse import fuse_scan
    from hcdata.labels.labelsets import read_set
    from hcdata.renders import load_scan

    fuse_scan(R / SID, consistency=False)
    scan = load_scan(R / SID)
    done = threading.Event()
    got = {}

    def reader():
        got.update(read_set(scan, fmt.FUSED_LABELS_DIR))
        done.set()

    with publish.scan_lock(R / SID, "test writer"):
        t = threading.Thread(target=reader)
        t.start()
        assert not done.wait(0.4)  # blocked by the writer
    t.join(30)
    assert done.is_set() and sorted(got) == sorted(_views(R / SID))
    with publish.scan_lock(R / SID, "reader", shared=True):  # readers share; a writer waits
        assert _try_lock(R / SID, shared=True) == "locked"
        assert isinstance(_try_lock(R / SID), publish.BusyError)
