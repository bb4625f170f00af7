"""Shard integrity under damage: fletcher32 per chunk, so a flipped byte is an error naming the
shard, scan, pass and view, never wrong values read silently (issue 13)."""
from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _fake_renders import make_renders  # noqa: E402

from hcdata.shards import ShardError, ShardReadError, open_shards  # noqa: E402
from hcdata.shards.pack import pack  # noqa: E402

IDS = ["c0", "c1", "c2"]


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("integ")
    r = make_renders(root / "renders", IDS, n_views=4, size=32)
    pack(r, root / "shards", progress=False, val_ratio=0.0)
    return root / "shards"


def _read_everything(out: Path) -> dict:
    """Every array a reader can get; a damaged part raises."""
    got = {}
    with open_shards(out) as ss:
        for sid in ss.scans():
            for p, a in ss.read_stored(sid).items():
                got[sid, p] = a
            got[sid, "labels"] = ss.labels(sid)
            cams = ss.cameras(sid)
            got[sid, "K"], got[sid, "w2c"] = cams["K"], cams["w2c"]
            got[sid, "meta"] = ss.meta(sid)
            b = ss.body(sid)
            for k, v in (b or {}).items():
                got[sid, "body", k] = v
    return got


def _chunk_offsets(path: Path, ds_name: str) -> list[tuple[int, int]]:
    with h5py.File(path, "r") as f:
        ds = f[ds_name]
        return [(ds.id.get_chunk_info(i).byte_offset, ds.id.get_chunk_info(i).size)
                for i in range(ds.id.get_num_chunks())]


def test_every_chunk_carries_a_checksum(packed):
    for shard in packed.glob("*.h5"):
        with h5py.File(shard, "r") as f:
            assert f.attrs["checksum"] == "fletcher32"
            seen = []
            f.visititems(lambda n, o: seen.append((n, o.fletcher32)) if isinstance(o, h5py.Dataset) else None)
            assert seen and all(ok for _, ok in seen), [n for n, ok in seen if not ok]


def test_flipped_byte_in_a_view_chunk_names_shard_scan_pass_view(packed, tmp_path):
    import shutil
    out = tmp_path / "shards"
    shutil.copytree(packed, out)
    with open_shards(out) as ss:
        shard = out / ss.info("c1")["shard"]
        view = ss.view_names("c1")[2]
    off, size = _chunk_offsets(shard, "scans/c1/rgb")[2]
    data = bytearray(shard.read_bytes())
    data[off + size // 2] ^= 0x10
    shard.write_bytes(bytes(data))
    with open_shards(out) as ss:
        ok = ss.read("c1", [0, 1, 3], ["rgb"])  # the other chunks still read
        assert ok["rgb"].shape[0] == 3
        with pytest.raises(ShardReadError) as e:
            ss.read("c1", [2], ["rgb"])
    msg = str(e.value)
    assert shard.name in msg and "'c1'" in msg and "'rgb'" in msg and repr(view) in msg
    assert "\n" not in msg


def test_random_flips_never_read_wrong_values(packed, tmp_path):
    """Bytes flipped anywhere: each read either fails with a ShardError or returns the original."""
    import shutil
    want = _read_everything(packed)
    shard = sorted(packed.glob("*.h5"))[0]
    clean = shard.read_bytes()
    rng = np.random.default_rng(13)
    caught = 0
    for trial in range(12):
        out = tmp_path / f"t{trial}"
        shutil.copytree(packed, out)
        data = bytearray(clean)
        # flip inside the stored data (where silent damage used to hide), 3 bytes per trial
        for pos in rng.integers(len(data) // 4, len(data), 3):
            data[int(pos)] ^= int(rng.integers(1, 256))
        (out / shard.name).write_bytes(bytes(data))
        try:
            got = _read_everything(out)
        except (ShardError, OSError, KeyError, ValueError):
            caught += 1
            continue
        for k, v in want.items():
            if isinstance(v, dict):
                assert got[k] == v, k
            else:
                np.testing.assert_array_equal(got[k], v, err_msg=str(k))
    assert caught >= 6, caught  # most flips land in chunk data and must be caught


def test_verify_names_a_damaged_chunk_and_goes_on(packed, tmp_path):
    import shutil

    from hcdata.shards.verify import verify
    out = tmp_path / "shards"
    shutil.copytree(packed, out)
    with open_shards(out) as ss:
        shard = out / ss.info("c0")["shard"]
    off, size = _chunk_offsets(shard, "scans/c0/depth")[1]
    data = bytearray(shard.read_bytes())
    data[off + size // 3] ^= 0x01
    shard.write_bytes(bytes(data))
    problems = [str(p) for p in verify(out)]
    assert any("depth[" in p and "checksum" in p and ":c0" in p for p in problems), problems
    # the other scans were still checked (no "unreadable" for the whole shard)
    assert not any("unreadable" in p for p in problems), problems


def test_verify_checks_alpha_iff_depth(packed, tmp_path):
    import shutil

    from hcdata.shards.verify import verify
    out = tmp_path / "shards"
    shutil.copytree(packed, out)
    with open_shards(out) as ss:
        shard = out / ss.info("c2")["shard"]
    with h5py.File(shard, "r+") as f:
        a = f["scans/c2/alpha"][3]
        ys, xs = np.nonzero(a)
        a[ys[0], xs[0]] = 0  # covered pixel with depth, now "background"
        f["scans/c2/alpha"][3] = a
    problems = [str(p) for p in verify(out)]
    assert any("alpha and depth disagree on 1 pixels" in p and ":c2" in p for p in problems), problems


def _fill_disk_at(monkeypatch, n: int, h5py_style: bool):
    """ShardWriter.add fails like a full disk from the n-th scan on (HDF5's message or errno)."""
    import errno
    import os

    from hcdata.shards import writer as writer_mod
    real, calls = writer_mod.ShardWriter.add, {"n": 0}

    def add(self, scan):
        calls["n"] += 1
        if calls["n"] >= n:
            if h5py_style:  # what h5py raises from a chunk write on a full disk
                raise RuntimeError("Unable to synchronously write data (file write failed: time = x, "
                                   f"filename = '{self.tmp}', errno = 28, error message = 'No space "
                                   "left on device')")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, scan)

    monkeypatch.setattr(writer_mod.ShardWriter, "add", add)


@pytest.mark.parametrize("h5py_style", [True, False])
def test_disk_full_during_pack_one_line_nothing_half_published(tmp_path, monkeypatch, h5py_style):
    from hcdata.shards import read_index
    from hcdata.shards.verify import verify
    renders = make_renders(tmp_path / "renders", ["f0", "f1", "f2", "f3"], n_views=4, size=32)
    out = tmp_path / "shards"
    _fill_disk_at(monkeypatch, 3, h5py_style)
    with pytest.raises(ShardError) as e:
        pack(renders, out, progress=False, val_ratio=0.0, target_shard_mb=0.01)  # one scan per shard
    msg = str(e.value)
    assert "\n" not in msg and "disk full while writing .tmp-shard-00002.h5" in msg and "2 finished shards" in msg
    assert sorted(read_index(out)["scans"]) == ["f0", "f1"] and verify(out) == []
    assert not list(out.glob(".tmp-*")) and sorted(p.name for p in out.glob("*.h5")) == [
        "shard-00000.h5", "shard-00001.h5"]
    monkeypatch.undo()
    rep = pack(renders, out, progress=False, target_shard_mb=0.01)  # free space, rerun: the rest
    assert sorted(rep.packed) == ["f2", "f3"] and verify(out) == []


def test_cli_pack_disk_full_is_one_line(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from hcdata.cli import app
    renders = make_renders(tmp_path / "renders", ["g0", "g1"], n_views=4, size=32)
    _fill_disk_at(monkeypatch, 1, True)
    r = CliRunner().invoke(app, ["pack", str(renders), "-o", str(tmp_path / "shards"), "--quiet"])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "disk full" in lines[0], r.stderr


def test_real_full_disk_pack_does_not_crash(tmp_path):
    """The probe itself on a 3 MB tmpfs (root only; skipped elsewhere): rc 2 and one line, not the
    HDF5 error storm and segfault (rc 139) of a chunk cache flushed in a destructor."""
    import os
    import subprocess
    import sys
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("needs root to mount a tiny tmpfs")
    try:
        renders = make_renders(tmp_path / "renders", [f"d{i}" for i in range(8)], n_views=8, size=64)
        root = Path(__file__).resolve().parents[1]
        cp = subprocess.run([sys.executable, "-m", "hcdata", "pack", str(renders), "-o", str(mnt / "shards"),
                             "--compression", "none", "--shard-mb", "0.7", "--quiet"],
                            capture_output=True, text=True, cwd=root, timeout=300,
                            env={**os.environ, "PYTHONPATH": str(root)})
        lines = [ln for ln in cp.stderr.splitlines() if ln.strip()]
        assert cp.returncode == 2 and len(lines) == 1 and "disk full" in lines[0], (cp.returncode, cp.stderr[-1500:])
        from hcdata.shards.verify import verify
        assert verify(mnt / "shards") == [] and not list((mnt / "shards").glob(".tmp-*"))
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
