"""hcdata pack / verify: round trip, resume after a kill, parts + merge, split, invalid scans."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _fake_renders import make_renders, write_scan  # noqa: E402

from hcdata import format as fmt  # noqa: E402
from hcdata.shards import pack as packmod  # noqa: E402
from hcdata.shards.pack import hash_split, merge, pack, part_of  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402
from hcdata.format import sha256_file  # noqa: E402
from hcdata.shards import open_shards, read_index  # noqa: E402
from hcdata.shards.verify import verify  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
IDS = [f"s{i:02d}" for i in range(6)]


@pytest.fixture(scope="module")
def renders(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("renders")
    make_renders(root, IDS[:5])
    write_scan(root, IDS[5], body=False, n_labelled=0)  # a --no-body scan: fewer passes, no labels
    return root


def _copy(renders: Path, tmp: Path) -> Path:
    dst = tmp / "renders"
    shutil.copytree(renders, dst)
    return dst


def assert_consistent(out: Path, expect_ids) -> dict:
    """Manifest lists each scan once, only finished shards, no temp files, verify clean."""
    index = read_index(out)
    assert sorted(index["scans"]) == sorted(expect_ids)
    for name, s in index["shards"].items():
        assert not name.startswith(".") and (out / name).is_file()
        assert sha256_file(out / name) == s["sha256"]
    in_shards = [sid for s in index["shards"].values() for sid in s["scans"] if sid not in s.get("superseded", ())]
    assert all(sid in index["shards"][e["shard"]]["scans"] for sid, e in index["scans"].items())
    assert sorted(in_shards) == sorted(set(in_shards)), "a scan packed twice"
    assert not list(out.glob(".tmp-*")), "temp file left behind"
    assert [str(p) for p in verify(out)] == []
    return index


def test_round_trip_bit_exact(renders, tmp_path):
    out = tmp_path / "shards"
    rep = pack(renders, out, target_shard_mb=0.15, progress=False)
    assert sorted(rep.packed) == IDS and not rep.invalid
    assert len(rep.shards) >= 2  # small target: several shards, scans never split
    index = assert_consistent(out, IDS)
    ss = open_shards(out, validate=True)
    for sid in IDS:
        scan = load_scan(renders / sid)
        assert ss.passes(sid) == list(scan.passes)
        assert ss.view_names(sid) == scan.view_names
        views = scan.view_names
        got = ss.read(sid)
        for p in scan.passes:
            ref = np.stack([scan.read(v, p) for v in views])
            assert got[p].dtype == ref.dtype and np.array_equal(got[p], ref), (sid, p)
            stored = np.stack([scan.read_stored(v, p) for v in views])
            assert np.array_equal(ss.read_stored(sid, passes=[p])[p], stored)
        assert ss.labelled_views(sid) == scan.labelled_views()
        if scan.labelled_views():
            lab = ss.labels(sid)
            assert np.array_equal(lab, np.stack([scan.labels(v) for v in scan.labelled_views()]))
        cams = ss.cameras(sid)
        assert np.array_equal(cams["K"], np.stack([c.K for c in scan.cameras]))
        assert np.array_equal(cams["w2c"], np.stack([c.w2c for c in scan.cameras]))
        assert cams["tiers"] == [c.tier for c in scan.cameras]
        assert ss.meta(sid) == scan.meta
        assert np.array_equal(ss.normalization(sid).center, scan.normalization.center)
        b = ss.body(sid)
        if scan.body is None:
            assert b is None
        else:
            for k in ("vertices", "faces", "parts"):
                assert np.array_equal(b[k], scan.body[k])
        src = ss.source_checksums(sid)
        assert src["meta.json"] == sha256_file(renders / sid / "meta.json")
        assert src[f"rgb/{views[0]}.png"] == sha256_file(renders / sid / "rgb" / f"{views[0]}.png")
        assert ss.rig(sid) == scan.meta["rig"]
    # Index carries counts, split and per-view chunks (one chunk per view)
    assert index["counts"]["scans"] == 6 and index["counts"]["train"] + index["counts"]["val"] == 6
    with h5py.File(out / index["scans"]["s00"]["shard"]) as f:
        ds = f["scans/s00/rgb"]
        assert ds.chunks == (1,) + ds.shape[1:]


def test_second_run_skips_and_appends(renders, tmp_path):
    r = _copy(renders, tmp_path)
    out = tmp_path / "shards"
    pack(r, out, progress=False)
    first = {p.name: sha256_file(p) for p in out.glob("*.h5")}
    rep = pack(r, out, progress=False)
    assert rep.packed == [] and sorted(rep.skipped) == IDS and rep.shards == []
    write_scan(r, "t00")
    write_scan(r, "t01")
    rep = pack(r, out, progress=False)
    assert sorted(rep.packed) == ["t00", "t01"] and len(rep.shards) == 1
    # old shards untouched, byte for byte
    assert {n: sha256_file(out / n) for n in first} == first
    assert_consistent(out, IDS + ["t00", "t01"])


def test_changed_source_reported_then_repacked(renders, tmp_path):
    r = _copy(renders, tmp_path)
    out = tmp_path / "shards"
    pack(r, out, progress=False)
    scan = load_scan(r / "s01")
    rgb = scan.read_stored("full_001", "rgb").copy()
    rgb[0, 0] = 7
    fmt.write_png(fmt.pass_path(r / "s01", "rgb", "full_001"), rgb)
    rep = pack(r, out, progress=False)
    assert rep.changed == ["s01"] and rep.packed == []
    assert any("changed: s01" in line for line in rep.lines())
    rep = pack(r, out, progress=False, repack_changed=True)
    assert rep.packed == ["s01"]
    ss = open_shards(out)
    assert ss.read("s01", ["full_001"], ["rgb"])["rgb"][0, 0, 0, 0] == 7
    assert_consistent(out, IDS)


def test_incomplete_and_invalid_scans_skipped(renders, tmp_path):
    r = _copy(renders, tmp_path)
    (r / "s00" / "depth" / "full_002.png").unlink()  # missing pass file
    fmt.write_png(fmt.pass_path(r / "s01", "alpha", "full_000"), np.zeros((16, 16), np.uint8))  # wrong shape
    (r / "s02" / "normal" / "full_003.png").write_bytes(b"not a png")  # unreadable
    (r / "s03" / "meta.json").write_text("{broken")  # meta error
    (r / "u00").mkdir()  # never finished: no meta.json
    (r / ".tmp-u01-123").mkdir()  # renderer's temp dir: ignored silently
    out = tmp_path / "shards"
    rep = pack(r, out, progress=False)
    assert sorted(rep.packed) == ["s04", "s05"]
    bad = dict(rep.invalid)
    assert sorted(bad) == ["s00", "s01", "s02", "s03", "u00"]
    assert "depth/full_002.png: missing" in bad["s00"]
    assert "alpha/full_000.png" in bad["s01"] and "expected" in bad["s01"]
    assert "unreadable PNG" in bad["s02"]
    assert "meta.json" in bad["s03"] and "no meta.json" in bad["u00"]
    lines = rep.lines()
    assert sum(line.startswith("skipped: ") for line in lines) == 5
    assert_consistent(out, ["s04", "s05"])


def test_passes_subset(renders, tmp_path):
    out = tmp_path / "shards"
    rep = pack(renders, out, progress=False, passes=["rgb", "depth"])
    ss = open_shards(out)
    assert sorted(rep.packed) == IDS
    assert ss.passes("s00") == ["rgb", "depth"]
    with pytest.raises(KeyError):
        ss.read("s00", [0], ["normal"])


def test_corrupted_byte_caught_by_verify(renders, tmp_path):
    out = tmp_path / "shards"
    pack(renders, out, progress=False)
    assert verify(out) == []
    shard = sorted(out.glob("*.h5"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = [str(p) for p in verify(out)]
    assert any("sha256" in p and shard.name in p for p in problems)
    with pytest.raises(Exception, match="sha256"):
        open_shards(out, validate=True)


def test_verify_catches_bad_values(renders, tmp_path):
    out = tmp_path / "shards"
    pack(renders, out, progress=False)
    index = read_index(out)
    name = index["scans"]["s00"]["shard"]
    with h5py.File(out / name, "r+") as f:
        f["scans/s00/labels"][0, 0, 0] = 100  # not a class id
        w2c = f["scans/s00/w2c"]
        m = w2c[1]
        m[0, 0] = 3.0  # not a rotation
        w2c[1] = m
        f["scans/s00/K"][2] = np.full((3, 3), np.nan)
    problems = [str(p) for p in verify(out)]
    assert any("sha256" in p for p in problems)
    assert any("labels[" in p and "ids outside" in p for p in problems)
    assert any("orthonormal" in p for p in problems)
    assert any("non-finite" in p for p in problems)
    # the CLI exits non-zero, one line per problem
    cp = subprocess.run([sys.executable, "-c", "from hcdata.cli.pack import verify_command; import typer; "
                         "typer.run(verify_command)", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert cp.returncode == 1
    assert len(cp.stdout.strip().splitlines()) == len(problems)


_KILL_SCRIPT = """
import os, signal, sys
from hcdata.shards import pack as P
def hook(event, **info):
    if event == sys.argv[3] and info.get("n", 1) >= int(sys.argv[4]):
        os.kill(os.getpid(), signal.SIGKILL)
P.TEST_HOOK = hook
P.pack(sys.argv[1], sys.argv[2], target_shard_mb=float(sys.argv[5]), progress=False)
"""


@pytest.mark.parametrize("event,n,shard_mb", [("scan_written", 2, 1000.0), ("shard_renamed", 0, 0.15)])
def test_killed_pack_resumes(renders, tmp_path, event, n, shard_mb):
    """SIGKILL mid-shard (or between rename and manifest write), then rerun."""
    out = tmp_path / "shards"
    cp = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, str(renders), str(out), event, str(n), str(shard_mb)],
                        cwd=ROOT, capture_output=True, text=True)
    assert cp.returncode == -signal.SIGKILL, cp.stderr
    leftovers = list(out.glob(".tmp-*")) + list(out.glob("*.h5"))
    assert leftovers, "the kill should leave a temp or unlisted shard behind"
    if (out / "index.json").exists():
        index = read_index(out)
        listed = set(index["shards"])
        assert all(not n.startswith(".") for n in listed)
        assert all(index["scans"][s]["shard"] in listed for s in index["scans"])
    rep = pack(renders, out, target_shard_mb=shard_mb, progress=False)
    if event == "scan_written":
        assert rep.removed and sorted(rep.packed) == IDS
    else:
        assert rep.adopted  # finished shard kept, not rewritten
    assert_consistent(out, IDS)


def test_injected_exception_leaves_no_half_shard(renders, tmp_path, monkeypatch):
    out = tmp_path / "shards"

    def hook(event, **info):
        if event == "scan_written" and info["scan_id"] == "s03":
            raise RuntimeError("boom")

    monkeypatch.setattr(packmod, "TEST_HOOK", hook)
    with pytest.raises(RuntimeError, match="boom"):
        pack(renders, out, target_shard_mb=0.15, progress=False)
    index = read_index(out)
    assert "s03" not in index["scans"] and not list(out.glob(".tmp-*"))
    monkeypatch.setattr(packmod, "TEST_HOOK", None)
    pack(renders, out, target_shard_mb=0.15, progress=False)
    assert_consistent(out, IDS)


def test_parts_and_merge(renders, tmp_path):
    out = tmp_path / "shards"
    n = 3
    expect = {i: sorted(s for s in IDS if part_of(s, n) == i) for i in range(n)}
    for i in range(n):
        rep = pack(renders, out, part=f"{i}/{n}", progress=False, workers=2)
        assert sorted(rep.packed) == expect[i]
        assert all(s.startswith(f"p{i:03d}of{n:03d}-") for s in rep.shards)
    assert (out / "index.p000of003.json").is_file()
    assert any("not merged" in str(p) or "not in index.json" in str(p) for p in verify(out))
    merge(out)
    merge(out)  # idempotent
    assert_consistent(out, IDS)
    # a part rerun after the merge packs nothing again
    rep = pack(renders, out, part=(1, n), progress=False)
    assert rep.packed == [] and sorted(rep.skipped) == expect[1]
    # a plain run sees everything packed
    assert pack(renders, out, progress=False).packed == []


def test_split_stable_when_scans_added(tmp_path):
    ids = [f"scan{i:04d}" for i in range(400)]
    split = {s: hash_split(s, 0.1, 7) for s in ids}
    assert 20 < sum(v == "val" for v in split.values()) < 60
    more = ids + [f"new{i:04d}" for i in range(400)]
    assert all(hash_split(s, 0.1, 7) == split[s] for s in ids)
    assert {hash_split(s, 0.1, 8) for s in more} == {"train", "val"}
    # through pack: the split recorded for old scans does not move when new scans are packed
    r = make_renders(tmp_path / "r", IDS[:4])
    out = tmp_path / "shards"
    pack(r, out, val_ratio=0.5, seed=3, progress=False)
    before = {s: e["split"] for s, e in read_index(out)["scans"].items()}
    make_renders(r, ["x1", "x2", "x3"])
    pack(r, out, progress=False)  # settings kept from the manifest
    after = read_index(out)
    assert {s: after["scans"][s]["split"] for s in before} == before
    assert after["split"] == {"method": "hash", "val_ratio": 0.5, "seed": 3}
    assert all(e["split"] == hash_split(s, 0.5, 3) for s, e in after["scans"].items())


def test_val_list(renders, tmp_path):
    lst = tmp_path / "val.txt"
    lst.write_text("# THuman-style test list\ns01\ns04  # trailing comment\n\nnot_a_scan\n")
    out = tmp_path / "shards"
    pack(renders, out, val_list=lst, progress=False)
    ss = open_shards(out)
    assert ss.scans("val") == ["s01", "s04"]
    assert ss.scans("train") == [s for s in IDS if s not in ("s01", "s04")]
    # a change of split settings is reported
    rep = pack(renders, out, val_ratio=0.2, progress=False)
    assert any("split settings changed" in line for line in rep.lines())


def test_cli_pack_help_and_run(renders, tmp_path):
    code = ("import typer; from hcdata.cli.pack import pack_command, verify_command; app = typer.Typer(); "
            "app.command('pack')(pack_command); app.command('verify')(verify_command); app()")
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    cp = subprocess.run([sys.executable, "-c", code, "pack", "--help"], capture_output=True, text=True, cwd=ROOT, env=env)
    assert cp.returncode == 0
    for opt in ("--out", "--shard-mb", "--workers", "--part", "--val-ratio", "--seed", "--val-list", "--merge", "--passes"):
        assert opt in cp.stdout
    out = tmp_path / "shards"
    cp = subprocess.run([sys.executable, "-c", code, "pack", str(renders), "--out", str(out), "-q", "--val-ratio", "0.3"],
                        capture_output=True, text=True, cwd=ROOT, env=env)
    assert cp.returncode == 0, cp.stderr
    assert "packed 6 scans" in cp.stderr
    assert json.loads((out / "index.json").read_text())["split"]["val_ratio"] == 0.3
    cp = subprocess.run([sys.executable, "-c", code, "verify", str(out)], capture_output=True, text=True, cwd=ROOT, env=env)
    assert cp.returncode == 0 and cp.stdout == ""


@pytest.mark.parametrize("codec", ["none", "lzf", "gzip-1+shuffle", "zstd-1"])
def test_round_trip_each_codec(renders, tmp_path, codec):
    if codec.startswith("zstd"):
        pytest.importorskip("hdf5plugin")
    out = tmp_path / "shards"
    pack(renders, out, progress=False, compression=codec)
    index = read_index(out)
    assert {s["compression"] for s in index["shards"].values()} == {codec}
    ss = open_shards(out)
    scan = load_scan(renders / "s02")
    got = ss.read("s02", [1, 3])
    for p in scan.passes:
        assert np.array_equal(got[p], np.stack([scan.read(v, p) for v in ("full_001", "full_003")]))
    assert verify(out) == []


def test_real_renders_round_trip(tmp_path):
    """hcdata synth + hcdata render (64², EGL) -> pack -> reader equals RenderedScan, verify clean."""
    env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl"), "PYGLET_HEADLESS": "1"}
    for args in (["synth", "-o", str(tmp_path / "samples"), "-n", "1"],
                 ["render", str(tmp_path / "samples"), "-o", str(tmp_path / "renders"), "--size", "64"]):
        cp = subprocess.run([sys.executable, "-m", "hcdata", *args], capture_output=True, text=True, cwd=ROOT, env=env)
        if cp.returncode != 0:
            pytest.skip(f"renderer unavailable here: {cp.stderr.strip()[-200:]}")
    out = tmp_path / "shards"
    rep = pack(tmp_path / "renders", out, progress=False)
    assert len(rep.packed) == 1 and not rep.invalid
    ss = open_shards(out, validate=True)
    sid = rep.packed[0]
    scan = load_scan(tmp_path / "renders" / sid)
    got = ss.read(sid)
    for p in scan.passes:
        assert np.array_equal(got[p], np.stack([scan.read(v, p) for v in scan.view_names])), p
    assert np.array_equal(ss.cameras(sid)["w2c"], np.stack([c.w2c for c in scan.cameras]))
    assert verify(out) == []


def test_each_renders_folder_keeps_its_own_exclusions_in_one_pack(rendered64, tmp_path):
    """Two renders folders packed into one shards folder: each one's exclude.txt applies to its
    own scans and both stay recorded (a second folder does not erase the first one's list)."""
    from hcdata.shards.pack import pack
    from hcdata.shards.verify import excluded_scans

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(rendered64, a, ignore=shutil.ignore_patterns("exclude.txt"))
    b.mkdir()
    ids = sorted(p.name for p in a.iterdir() if (p / "meta.json").is_file())
    assert len(ids) >= 3
    shutil.move(str(a / ids[2]), b / ids[2])
    (a / "exclude.txt").write_text(f"{ids[0]} blurry\n")
    (b / "exclude.txt").write_text(f"{ids[2]} misaligned\n")
    out = tmp_path / "shards"
    pack(a, out, progress=False)
    pack(b, out, progress=False)
    index = json.loads((out / "index.json").read_text())
    assert sorted(index["scans"]) == [ids[1]]
    assert excluded_scans(out) == {ids[0]: "blurry", ids[2]: "misaligned"}
    # the first folder's list shrinks to nothing: only the second one's exclusion stays
    (a / "exclude.txt").write_text("")
    pack(a, out, progress=False)
    assert excluded_scans(out) == {ids[2]: "misaligned"}
    assert sorted(json.loads((out / "index.json").read_text())["scans"]) == sorted([ids[0], ids[1]])
