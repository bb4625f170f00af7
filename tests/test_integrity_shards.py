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
