"""Trainer under faults (issue 13): non-finite weights never saved, damaged shard chunks stop the
run or are skipped and counted, a damaged latest checkpoint falls back to the newest usable one,
bad config values and other expected failures are one line."""
import json
import shutil
from pathlib import Path

import h5py
import pytest
import torch
from typer.testing import CliRunner

from hcmodel import checkpoint as ck
from hcmodel.config import tiny_config
from hcmodel.train import NonFiniteParameters, train

FAST = ["data.resolution=16", "data.num_workers=0", "train.batch_size=2", "train.log_every=1",
        "train.val_every=0", "train.image_every=0", "train.ckpt_every=0", "train.progress=false",
        "train.warmup_steps=2", "train.lr=0.003", "data.num_targets=1", "data.num_label_views=1",
        "loss.lpips=0", "data.target_tiers=[full]"]
QUIET = dict(log=lambda *a: None)
TINY = ["preset=tiny", *FAST]


def cli_train(shards, out, *overrides) -> tuple[int, list[str]]:
    """hcmodel train in-process: (exit code, stderr lines)."""
    from hcmodel.cli import app
    r = CliRunner().invoke(app, ["train", str(shards), "-o", str(out), *TINY, *overrides])
    return r.exit_code, r.stderr.strip().splitlines()


def fast_cfg(steps=4, *extra):
    return tiny_config([*FAST, f"train.stages=[{{iters: {steps}, resolution: 16}}]", *extra])


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


def _damage_rgb(shards: Path, tmp: Path, scan_ids) -> Path:
    """A copy of the shards with one byte flipped in every rgb chunk of ``scan_ids``."""
    from hcdata.shards import open_shards
    out = tmp / "damaged"
    shutil.copytree(shards, out)
    with open_shards(out) as ss:
        where = {sid: out / ss.info(sid)["shard"] for sid in scan_ids}
    for sid, shard in where.items():
        with h5py.File(shard, "r") as f:
            ds = f[f"scans/{sid}/rgb"]
            spots = [ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())]
        data = bytearray(shard.read_bytes())
        for c in spots:
            data[c.byte_offset + c.size // 2] ^= 0x40
        shard.write_bytes(bytes(data))
    return out


def test_update_to_inf_stops_and_is_never_checkpointed(shards, tmp_path):
    """train.lr=1e6: decay factor 1 - lr*wd < -1 blows weights up with finite gradients."""
    run = tmp_path / "run"
    with pytest.raises(NonFiniteParameters, match="non-finite"):
        train(fast_cfg(30, "train.lr=1e6", "train.ckpt_every=1", "train.keep_ckpts=0"), shards, run, **QUIET)
    saved = ck.list_checkpoints(run)
    assert saved, "the finite steps before the blow-up are checkpointed"
    for p in saved:
        assert ck.nonfinite_tensors(ck.load_checkpoint(p)["model"]) == [], p


def test_cli_reports_nonfinite_in_one_line(shards, tmp_path, monkeypatch):
    from hcmodel import train as train_mod
    monkeypatch.setattr(train_mod, "nonfinite_parameters", lambda model: ["blocks.0.w"])
    rc, err = cli_train(shards, tmp_path / "r")
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith("hcmodel train: error: step 1: ") and "non-finite" in err[0], err
    assert not ck.list_checkpoints(tmp_path / "r")


@pytest.mark.parametrize("workers", [0, 1])
def test_damaged_chunk_stops_training_naming_it(shards, tmp_path, workers):
    from hcdata.shards import ShardReadError, open_shards
    train_ids = open_shards(shards).scans("train")
    bad = _damage_rgb(shards, tmp_path, train_ids)
    with pytest.raises(ShardReadError) as e:
        train(fast_cfg(2, f"data.num_workers={workers}"), bad, tmp_path / "run", **QUIET)
    msg = str(e.value)
    assert any(repr(i) in msg for i in train_ids) and "'rgb'" in msg and "view 'full_" in msg and ".h5" in msg and "on_corrupt=skip" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("workers", [0, 1])
def test_damaged_chunk_skipped_and_counted(shards, tmp_path, workers):
    from hcdata.shards import open_shards
    train_ids = open_shards(shards).scans("train")
    bad = _damage_rgb(shards, tmp_path, train_ids[:1])
    said = []
    s = train(fast_cfg(2, "data.on_corrupt=skip", f"data.num_workers={workers}"), bad, tmp_path / "run",
              log=said.append)
    assert s["step"] == 2
    events = [json.loads(x) for x in open(tmp_path / "run" / "log.jsonl") if '"corrupt"' in x]
    # 2 steps x 2 samples = one epoch over the 4 train scans: the damaged one comes up once
    assert len(train_ids) == 4
    assert s["corrupt_samples"] == len(events) == 1, (s["corrupt_samples"], len(events))
    assert all(repr(train_ids[0]) in e["error"] for e in events)
    assert sum("skipped a damaged sample" in str(x) for x in said) == 1


def test_truncated_latest_checkpoint_falls_back(shards, tmp_path):
    run = tmp_path / "run"
    train(fast_cfg(3, "train.ckpt_every=1", "train.max_steps=2"), shards, run, **QUIET)
    paths = ck.list_checkpoints(run)
    assert [p.name for p in paths] == ["step_00000001.pt", "step_00000002.pt"]
    data = paths[-1].read_bytes()
    paths[-1].write_bytes(data[: len(data) // 2])
    said = []
    s = train(fast_cfg(3, "train.ckpt_every=0"), shards, run, log=said.append)
    assert s["resumed_from"] == str(paths[0]) and s["step"] == 3
    text = "\n".join(map(str, said))
    assert "step_00000002.pt: unreadable checkpoint" in text and f"falling back to {paths[0]}" in text


def test_no_usable_checkpoint_is_one_error_naming_the_folder(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "step_00000001.pt").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ck.CheckpointError, match="no usable checkpoint"):
        ck.load_latest_usable(tmp_path, log=lambda *a: None)
    torch.save({"format": ck.FORMAT, "version": ck.VERSION, "step": 2,
                "model": {"w": torch.tensor([1.0, float("inf")])}}, tmp_path / "checkpoints" / "step_00000002.pt")
    with pytest.raises(ck.CheckpointError, match="no usable"):
        ck.load_latest_usable(tmp_path, log=lambda *a: None)


@pytest.mark.parametrize("override,key", [("train.batch_size=-1", "train.batch_size"), ("train.lr=-1.0", "train.lr"),
                                          ("train.stages=[]", "train.stages"), ("data.num_workers=-2", "data.num_workers"),
                                          ("data.on_corrupt=ignore", "data.on_corrupt"),
                                          ("train.betas=[0.9, 1.5]", "train.betas")])
def test_config_ranges_validated(override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        tiny_config([override])


@pytest.mark.parametrize("override,expect", [("train.batch_size=abc", "expected an integer"),
                                             ("train.batch_size=-1", "train.batch_size must be >= 1")])
def test_cli_config_errors_are_one_line(shards, tmp_path, override, expect):
    rc, err = cli_train(shards, tmp_path / "r", override)
    assert rc == 1 and len(err) == 1 and expect in err[0], err


def test_cli_zero_training_scans_and_read_only_output_are_one_line(shards, tmp_path):
    from hcdata.shards import read_index
    empty = tmp_path / "valonly"
    shutil.copytree(shards, empty)
    idx = read_index(empty)
    for e in idx["scans"].values():
        e["split"] = "val"
    (empty / "index.json").write_text(json.dumps(idx))
    rc, err = cli_train(empty, tmp_path / "r")
    assert rc == 1 and len(err) == 1 and "no scans in split 'train'" in err[0], err
    ro = tmp_path / "ro"
    ro.write_text("a file where the run folder should go")
    rc, err = cli_train(shards, ro / "run")
    assert rc == 1 and len(err) == 1 and str(ro) in err[0], err
