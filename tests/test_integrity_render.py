"""Render stage under faults (issue 13): one claim per scan, exact temp-folder matching, a
completeness check before publishing, dead workers, a full disk, the umask, safe names,
failures.json per --part, and a scan id reused by a different mesh."""
import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hcdata import format as fmt
from hcdata.render import RenderOptions, render_all
from hcdata.render import run as run_mod
from hcdata.render.guard import ScanBusy, dead_temps, scan_claim
from hcdata.renders import list_scans, load_scan
from hcdata.scans import discover_scans

from conftest import small_rig

ROOT = Path(__file__).resolve().parents[1]
OPTS = RenderOptions(rig=small_rig(32))


def one_scan(sample_scans, root: Path, name: str = "good", which: str = "synth_000_000") -> Path:
    d = root / name
    shutil.copytree(sample_scans / which, d)
    for f in d.iterdir():
        if f.stem == which:
            f.rename(d / f"{name}{f.suffix}")
    return root


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def test_claimed_scan_is_not_touched_by_a_second_render(sample_scans, tmp_path):
    scans = one_scan(sample_scans, tmp_path / "scans", "busy")
    one_scan(sample_scans, scans, "free", "synth_000_001")
    out = tmp_path / "out"
    with scan_claim(out, "busy"):  # another process (a second open file) holds it
        with pytest.raises(ScanBusy):
            with scan_claim(out, "busy"):
                pass
        res = {r.scan_id: r for r in render_all(discover_scans(scans), out, OPTS)}
    assert res["free"].status == "rendered"
    assert res["busy"].status == "failed" and "another process is rendering" in res["busy"].reason
    assert not (out / "busy").exists() and leftovers(out) == []
    assert [f["scan_id"] for f in json.loads((out / "failures.json").read_text())] == ["busy"]


_CONCURRENT = """
import sys
from hcdata.render import RenderOptions, render_all
from hcdata.render.rig import RigConfig
from hcdata.scans import discover_scans
r = render_all(discover_scans(sys.argv[1]), sys.argv[2], RenderOptions(rig=RigConfig(width=32, height=32)))
print(r[0].status, r[0].reason)
"""


def test_two_processes_render_one_scan_into_one_folder(sample_scans, tmp_path):
    """The probe of issue 13: both used to publish, one with a half-written folder."""
    scans = one_scan(sample_scans, tmp_path / "scans", "twice")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-c", _CONCURRENT, str(scans), str(out)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600)[0].strip() for p in procs]
    assert any(o.startswith("rendered") for o in outs), outs
    scan = load_scan(out / "twice")
    n = len(scan.view_names)
    for p in scan.passes:
        assert len(list((out / "twice" / p).glob("*.png"))) == n, p
    assert leftovers(out) == []


def test_dead_temps_match_exactly_and_escape_globs(tmp_path):
    for name in (".tmp-a-12", ".tmp-a-1-34", ".tmp-ab-5", ".tmp-s1-6", ".tmp-s[1]-7", ".tmp-a-x"):
        (tmp_path / name).mkdir()
    assert [p.name for p in dead_temps(tmp_path, "a")] == [".tmp-a-12"]
    assert [p.name for p in dead_temps(tmp_path, "s[1]")] == [".tmp-s[1]-7"]  # not .tmp-s1-6
    assert [p.name for p in dead_temps(tmp_path, "a-1")] == [".tmp-a-1-34"]


def test_incomplete_render_is_never_published(sample_scans, tmp_path, monkeypatch):
    scans = one_scan(sample_scans, tmp_path / "scans")
    out = tmp_path / "out"
    real = fmt.write_png

    def loses_one(path, stored):  # a write that "succeeded" but left no file
        if Path(path).parent.name == "depth" and Path(path).stem == "full_003":
            return
        real(path, stored)

    monkeypatch.setattr(fmt, "write_png", loses_one)
    r = render_all(discover_scans(scans), out, OPTS)[0]
    assert r.status == "failed" and "incomplete render" in r.reason and "depth/full_003.png" in r.reason
    assert not (out / "good").exists() and leftovers(out) == []


def test_a_killed_worker_fails_its_scan_and_the_run_ends(sample_scans, tmp_path):
    scans = tmp_path / "scans"
    for k, which in enumerate(("synth_000_000", "synth_000_001", "synth_000_002")):
        one_scan(sample_scans, scans, f"w{k}", which)
    out = tmp_path / "out"
    script = ("import sys; from hcdata.render import RenderOptions, render_all; "
              "from hcdata.render.rig import RigConfig; from hcdata.scans import discover_scans; "
              "rs = render_all(discover_scans(sys.argv[1]), sys.argv[2], "
              "RenderOptions(rig=RigConfig(width=32, height=32)), workers=2); "
              "print(sorted((r.scan_id, r.status) for r in rs))")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HCDATA_TEST_DIE_ON": "w1"}
    cp = subprocess.run([sys.executable, "-c", script, str(scans), str(out)], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=900)  # the bug: this hung forever
    assert cp.returncode == 0, cp.stderr[-2000:]
    assert cp.stdout.strip() == str([("w0", "rendered"), ("w1", "failed"), ("w2", "rendered")])
    failures = json.loads((out / "failures.json").read_text())
    assert [f["scan_id"] for f in failures] == ["w1"] and "worker process" in failures[0]["reason"]
    assert not (out / "w1").exists()


def test_disk_full_stops_with_one_line_and_publishes_nothing_half_done(sample_scans, tmp_path, monkeypatch):
    scans = one_scan(sample_scans, tmp_path / "scans", "a0")
    one_scan(sample_scans, scans, "a1", "synth_000_001")
    out = tmp_path / "out"
    render_all(discover_scans(scans)[:1], out, OPTS)  # a0 finished before the disk fills
    real, calls = fmt.tempfile.mkstemp, {"n": 0}

    def full_after_some(*a, **k):
        calls["n"] += 1
        if calls["n"] > 10:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*a, **k)

    monkeypatch.setattr(fmt.tempfile, "mkstemp", full_after_some)
    with pytest.raises(run_mod.DiskFull) as e:
        render_all(discover_scans(scans), out, OPTS)
    msg = str(e.value)
    assert "\n" not in msg and "disk full" in msg and str(out / ".tmp-a1-") in msg, msg
    assert "failures.json not updated either" in msg
    monkeypatch.setattr(fmt.tempfile, "mkstemp", real)
    assert [p.name for p in list_scans(out)] == ["a0"] and not (out / "a1").exists()
    assert leftovers(out) == []
    load_scan(out / "a0").read("full_000", "rgb")


def test_cli_disk_full_is_one_line_rc1(sample_scans, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from hcdata.cli import app
    scans = one_scan(sample_scans, tmp_path / "scans")
    monkeypatch.setattr(fmt.tempfile, "mkstemp", lambda *a, **k: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    r = CliRunner().invoke(app, ["render", str(scans), "-o", str(tmp_path / "out"), "--size", "32"])
    assert r.exit_code == 1
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "disk full" in lines[0] and "No space left on device" in lines[0], r.stderr


def test_outputs_honour_the_umask(sample_scans, tmp_path, monkeypatch):
    scans = one_scan(sample_scans, tmp_path / "scans")
    monkeypatch.setattr(fmt, "UMASK", 0o002)  # a process started with umask 002 (group-shared data)
    old = os.umask(0o002)
    try:
        out = tmp_path / "out"
        render_all(discover_scans(scans), out, OPTS)
    finally:
        os.umask(old)
    modes = {oct(p.stat().st_mode & 0o777) for p in (out / "good").rglob("*") if p.is_file()}
    modes.add(oct((out / "failures.json").stat().st_mode & 0o777))
    assert modes == {"0o664"}, modes


@pytest.mark.parametrize("name", ["my scan", "naïve", "-dash", "semi;colon"])
def test_unsafe_scan_names_refused_at_render_in_one_line(sample_scans, tmp_path, name):
    scans = one_scan(sample_scans, tmp_path / "scans", name)
    out = tmp_path / "out"
    r = render_all(discover_scans(scans), out, OPTS)[0]
    assert r.status == "failed" and "not a safe name" in r.reason and repr(name) in r.reason
    assert "\n" not in r.reason and not (out / name).exists()
    with pytest.raises(fmt.FormatError, match="not a safe name"):
        fmt.check_name("scan id", name, "x")
    assert fmt.check_name("view name", "full_000", "x") == "full_000"


def test_failures_of_each_part_are_kept(sample_scans, tmp_path):
    from hcdata.render import select_part
    scans = tmp_path / "scans"
    for k in range(4):
        one_scan(sample_scans, scans, f"p{k}", "synth_000_000")
    for d in ("p0", "p1"):  # one broken scan in each part
        (scans / d / f"{d}.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\ngarbage")
    out = tmp_path / "out"
    srcs = discover_scans(scans)
    parts = [select_part(srcs, (i, 2)) for i in range(2)]
    assert sorted(s.scan_id for s in parts[0] + parts[1]) == ["p0", "p1", "p2", "p3"]
    assert {"p0", "p1"} & {s.scan_id for s in parts[0]} and {"p0", "p1"} & {s.scan_id for s in parts[1]}
    for p in parts:
        render_all(p, out, OPTS)
    assert [f["scan_id"] for f in json.loads((out / "failures.json").read_text())] == ["p0", "p1"]
    # a rerun of part 0 after fixing its scan drops only that entry
    fixed = next(s.scan_id for s in parts[0] if s.scan_id in ("p0", "p1"))
    shutil.rmtree(scans / fixed)
    one_scan(sample_scans, scans, fixed, "synth_000_000")
    render_all([s for s in discover_scans(scans) if s.scan_id in {x.scan_id for x in parts[0]}], out, OPTS)
    assert [f["scan_id"] for f in json.loads((out / "failures.json").read_text())] == sorted({"p0", "p1"} - {fixed})


def test_same_id_from_a_different_mesh_is_not_already_done(sample_scans, tmp_path):
    first = one_scan(sample_scans, tmp_path / "first", "dup", "synth_000_000")
    second = one_scan(sample_scans, tmp_path / "second", "dup", "synth_000_001")
    copy = one_scan(sample_scans, tmp_path / "copy", "dup", "synth_000_000")  # same bytes elsewhere
    out = tmp_path / "out"
    assert render_all(discover_scans(first), out, OPTS)[0].status == "rendered"
    before = (out / "dup" / "meta.json").read_bytes()
    r = render_all(discover_scans(second), out, OPTS)[0]
    assert r.status == "failed" and "different mesh" in r.reason and str(first / "dup") in r.reason
    assert (out / "dup" / "meta.json").read_bytes() == before
    assert render_all(discover_scans(copy), out, OPTS)[0].status == "skipped"  # same sha256
