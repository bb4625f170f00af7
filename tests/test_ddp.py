"""DDP for real: `torchrun --nproc_per_node 2 -m hcmodel train ...` on CPU (gloo), a few steps."""
import json
import os
import subprocess
import sys

import pytest
import torch

from hcmodel import checkpoint as ck


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


def test_torchrun_two_cpu_processes(shards, tmp_path):
    run = tmp_path / "ddp"
    over = ["preset=tiny", "data.resolution=16", "train.stages=[{iters: 3, resolution: 16}]",
            "data.num_workers=0", "train.batch_size=1", "train.log_every=1", "train.ckpt_every=2",
            "train.val_every=3", "train.val_scans=2", "data.eval_view_stride=12", "train.image_every=0",
            "train.progress=false", "loss.lpips=0", "data.num_targets=1", "data.num_label_views=1",
            "train.warmup_steps=1", "train.lr=0.002"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "hcmodel", "train", str(shards), "-o", str(run), *over]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    assert summary["ranks_in_sync"] and len(summary["param_checksums"]) == 2  # DDP kept them equal
    recs = [json.loads(line) for line in open(run / "log.jsonl")]
    assert recs[0]["type"] == "start" and recs[0]["world_size"] == 2
    train_recs = [r for r in recs if r["type"] == "train"]
    assert [r["step"] for r in train_recs] == [1, 2, 3]
    assert all(r["samples_s"] > 0 and r["loss"] == r["loss"] for r in train_recs)
    val = [r for r in recs if r["type"] == "val"]
    assert len(val) == 1 and val[0]["n_images"] > 0          # both ranks' views, all-reduced
    # one checkpoint per save point, written once (rank 0), with both ranks' RNG states
    names = [c.name for c in ck.list_checkpoints(run)]
    assert names == ["step_00000002.pt", "step_00000003.pt"]
    c = torch.load(ck.latest_checkpoint(run), weights_only=True)
    assert len(c["rng"]) == 2 and c["world_size"] == 2


def test_torchrun_decode_f_only(shards, tmp_path):
    """model.decode_tokens=false (the paper's "decode f only"): no parameter may go without a
    gradient, or DDP's second step fails ("Expected to have finished reduction")."""
    run = tmp_path / "ddp_f_only"
    over = ["preset=tiny", "model.decode_tokens=false", "data.resolution=16",
            "train.stages=[{iters: 3, resolution: 16}]", "data.num_workers=0", "train.batch_size=1",
            "train.log_every=1", "train.ckpt_every=100", "train.val_every=0", "train.image_every=0",
            "train.progress=false", "loss.lpips=0", "data.num_targets=1", "data.num_label_views=1",
            "train.warmup_steps=1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "hcmodel", "train", str(shards), "-o", str(run), *over]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3 and summary["ranks_in_sync"]
