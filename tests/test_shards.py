"""ShardSet reader: view selection, pickling, concurrent readers (spawn + fork), DataLoader."""
from __future__ import annotations

import multiprocessing as mp
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _fake_renders import make_renders  # noqa: E402

from hcdata.shards.pack import pack  # noqa: E402
from hcdata.renders import load_scan  # noqa: E402
from hcdata.shards import ShardError, ShardSet, open_shards  # noqa: E402

IDS = ["a0", "a1", "a2", "a3"]


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("sh")
    r = make_renders(root / "renders", IDS, n_views=6, size=32)
    pack(r, root / "shards", target_shard_mb=0.1, progress=False, val_ratio=0.5, seed=1)
    return r, root / "shards"


def test_views_by_name_index_order_and_repeats(packed):
    r, out = packed
    ss = open_shards(out)
    scan = load_scan(r / "a1")
    names = scan.view_names
    got = ss.read("a1", views=[4, names[1], -1, 4], passes=["depth", "rgb"])
    assert list(got) == ["depth", "rgb"]
    for p in ("depth", "rgb"):
        ref = np.stack([scan.read(names[i], p) for i in (4, 1, 5, 4)])
        assert np.array_equal(got[p], ref)
    assert got["depth"].dtype == np.float32 and got["depth"].shape == (4, 32, 32)
    assert got["rgb"].dtype == np.uint8 and got["rgb"].shape == (4, 32, 32, 3)
    assert ss.view_indices("a1", names[2]) == [2]
    with pytest.raises(KeyError):
        ss.read("a1", views=["nope"])
    with pytest.raises(IndexError):
        ss.read("a1", views=[6])
    with pytest.raises(KeyError):
        ss.read("zz", views=[0])
    cams = ss.cameras("a1", views=[3, 0])
    assert cams["names"] == [names[3], names[0]]
    assert np.array_equal(cams["w2c"][0], scan.camera(names[3]).w2c)
    assert [c.name for c in ss.camera_objects("a1")] == names


def test_labels_and_fill(packed):
    r, out = packed
    ss = open_shards(out)
    scan = load_scan(r / "a0")
    lv = ss.labelled_views("a0")
    assert lv == scan.labelled_views() and len(lv) == 2
    unl = [v for v in scan.view_names if v not in lv][0]
    with pytest.raises(KeyError, match="no labels"):
        ss.labels("a0", [unl])
    lab = ss.labels("a0", [unl, lv[1]], fill_unlabelled=True)
    assert (lab[0] == 255).all() and np.array_equal(lab[1], scan.labels(lv[1]))


def test_splits_and_index(packed):
    _, out = packed
    ss = open_shards(out)
    assert sorted(ss.scans("train") + ss.scans("val")) == ss.scans() == IDS
    assert ss.scans("val") and ss.scans("train")  # ratio 0.5 on 4 ids, seed 1: both present
    with pytest.raises(ValueError):
        ss.scans("test")
    assert len(ss) == 4 and "a2" in ss and ss.info("a2")["n_views"] == 6


def test_pickle_carries_no_handle(packed):
    _, out = packed
    ss = open_shards(out)
    ss.read("a0", [0])  # opens a file in this process
    assert ss._files
    clone = pickle.loads(pickle.dumps(ss))
    assert clone._files == {} and clone.scans() == ss.scans()
    assert np.array_equal(clone.read("a0", [0])["rgb"], ss.read("a0", [0])["rgb"])
    ss.close()
    assert ss._files == {}
    assert ss.read("a0", [1])["rgb"].shape == (1, 32, 32, 3)  # reopens


def test_missing_index_and_missing_shard(packed, tmp_path):
    with pytest.raises(ShardError, match="missing"):
        open_shards(tmp_path)
    _, out = packed
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(out, dst)
    ss = open_shards(dst)
    victim = ss.info("a3")["shard"]
    (dst / victim).unlink()
    with pytest.raises(ShardError, match="listed in the index but missing"):
        open_shards(dst, validate=True)
    with pytest.raises(ShardError, match="cannot open"):
        ss.read("a3", [0])


def _worker(args):
    ss, sid, views = args
    return sid, {p: a.sum(dtype=np.float64) for p, a in ss.read(sid, views).items()}


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_two_processes_read_one_shard(packed, method):
    _, out = packed
    ss = open_shards(out)
    # the parent has a file open before forking: children must not reuse that handle
    expected = {sid: _worker((ss, sid, [0, 2, 5]))[1] for sid in IDS}
    jobs = [(ss, sid, [0, 2, 5]) for sid in IDS for _ in range(3)]
    with mp.get_context(method).Pool(2) as pool:
        results = pool.map(_worker, jobs, chunksize=1)
    for sid, sums in results:
        assert sums == expected[sid]


def test_fork_child_gets_fresh_handles(packed):
    _, out = packed
    ss = open_shards(out)
    ss.read("a0", [0])
    parent_files = dict(ss._files)
    q = mp.get_context("fork").Queue()

    def child():
        ss.read("a0", [1])
        q.put(all(ss._files[k] is not parent_files.get(k) for k in ss._files))

    p = mp.get_context("fork").Process(target=child)
    p.start()
    assert q.get(timeout=30) is True
    p.join(30)
    assert p.exitcode == 0


class Views:
    """A tiny map-style Dataset over a ShardSet (module level: spawn pickles it)."""
    def __init__(self, ss: ShardSet):
        self.ss = ss
        self.items = [(s, i) for s in ss.scans() for i in range(ss.info(s)["n_views"])]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, k):
        sid, i = self.items[k]
        d = self.ss.read(sid, [i, (i + 1) % 6], passes=["rgb", "depth"])
        cam = self.ss.cameras(sid, [i, (i + 1) % 6])
        import torch

        return {"rgb": torch.from_numpy(d["rgb"]), "depth": torch.from_numpy(d["depth"]),
                "w2c": torch.from_numpy(cam["w2c"]), "k": k}



def test_dataloader_two_workers(packed):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    _, out = packed

    ss = open_shards(out)
    ds = Views(ss)
    seen = []
    for method in ("fork", "spawn"):
        dl = DataLoader(ds, batch_size=5, num_workers=2, multiprocessing_context=method, shuffle=False)
        ks = []
        for batch in dl:
            assert batch["rgb"].shape[1:] == (2, 32, 32, 3) and batch["depth"].dtype == torch.float32
            ks += batch["k"].tolist()
            for j, k in enumerate(batch["k"].tolist()):
                sid, i = ds.items[k]
                assert torch.equal(batch["depth"][j, 0], torch.from_numpy(ss.read(sid, [i], ["depth"])["depth"][0]))
        seen.append(ks)
    assert seen[0] == seen[1] == list(range(len(ds)))
