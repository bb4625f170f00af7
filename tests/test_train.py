"""Trainer: schedule, param groups, checkpoints (weights_only, atomic, keep-k, RNG), exact resume,
NaN skipping, the CLI (train / eval / infer) and the PLY layout."""
import json
import math
import random

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hcmodel import checkpoint as ck
from hcmodel.cli import app, normalize_overrides
from hcmodel.config import load_config, tiny_config
from hcmodel.train import lr_factor, param_groups, stage_at, train


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


FAST = ["data.resolution=16", "data.num_workers=0", "train.batch_size=2", "train.log_every=1",
        "train.val_every=0", "train.image_every=0", "train.ckpt_every=0", "train.progress=false",
        "train.warmup_steps=2", "train.lr=0.003", "data.num_targets=1", "data.num_label_views=1",
        "loss.lpips=0", "data.target_tiers=[full]"]


def fast_cfg(steps=4, *extra):
    return tiny_config([*FAST, f"train.stages=[{{iters: {steps}, resolution: 16}}]", *extra])


def train_losses(run_dir):
    recs = [json.loads(line) for line in open(run_dir / "log.jsonl")]
    return {r["step"]: r["loss"] for r in recs if r["type"] == "train"}


def test_lr_schedule_warmup_cosine():
    total, warm, peak, floor = 1000, 100, 4e-4, 1e-5
    lrs = [peak * lr_factor(s, total, warm, peak, floor) for s in range(total)]
    assert lrs[0] == pytest.approx(peak / warm) and lrs[warm - 1] == pytest.approx(peak)
    assert all(a < b for a, b in zip(lrs[:warm - 1], lrs[1:warm]))          # linear ramp
    assert all(a >= b for a, b in zip(lrs[warm:], lrs[warm + 1:]))           # cosine decay
    mid = warm + (total - warm) // 2
    assert lrs[mid] == pytest.approx(floor + (peak - floor) / 2, rel=1e-3)
    assert peak * lr_factor(total, total, warm, peak, floor) == pytest.approx(floor)


def test_stages_and_param_groups():
    cfg = load_config(None, [])
    assert stage_at(cfg, 0)[:2] == (0, 256) and stage_at(cfg, 79_999)[:2] == (0, 256)
    assert stage_at(cfg, 80_000)[:2] == (1, 512) and stage_at(cfg, 99_999)[:2] == (1, 512)
    from hcmodel.network import HumanCrafter
    m = HumanCrafter(tiny_config())
    decay, no_decay = param_groups(m, 0.05)
    assert decay["weight_decay"] == 0.05 and no_decay["weight_decay"] == 0.0
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim <= 1 for p in no_decay["params"])
    norms = [p for n, p in m.named_parameters() if "norm" in n and p.requires_grad]
    assert norms and all(any(p is q for q in no_decay["params"]) for p in norms)
    n_train = sum(p.numel() for p in m.parameters() if p.requires_grad)
    assert sum(p.numel() for g in (decay, no_decay) for p in g["params"]) == n_train


def test_checkpoint_files_and_rng(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    random.gauss(0, 1)  # leaves a cached gauss in python's state
    state = ck.rng_state()
    a = (random.random(), random.gauss(0, 1), np.random.rand(), np.random.randn(), torch.rand(3))
    paths = [ck.save_checkpoint(tmp_path, s, {"model": {"w": torch.ones(2) * s}, "rng": [state],
                                              "config": "x: 1\n"}, keep=2) for s in (5, 10, 15)]
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step_00000010.pt", "step_00000015.pt"]
    assert not paths[0].exists() and ck.latest_checkpoint(tmp_path) == paths[2]
    assert not [p for p in (tmp_path / "checkpoints").iterdir() if p.name.startswith(".")]  # no temps
    loaded = torch.load(paths[2], weights_only=True)           # plain tensors / str / ints only
    assert loaded["step"] == 15 and torch.equal(loaded["model"]["w"], torch.full((2,), 15.0))
    ck.set_rng_state(loaded["rng"][0])
    b = (random.random(), random.gauss(0, 1), np.random.rand(), np.random.randn(), torch.rand(3))
    assert a[:4] == b[:4] and torch.equal(a[4], b[4])
    with pytest.raises(ValueError, match="not an hcmodel checkpoint"):
        torch.save({"a": 1}, tmp_path / "x.pt")
        ck.load_checkpoint(tmp_path / "x.pt")


def test_resume_reproduces_the_uninterrupted_loss_curve(shards, tmp_path):
    n = 6
    straight = train(fast_cfg(n), shards, tmp_path / "straight", log=lambda *a: None)
    half = train(fast_cfg(n, f"train.max_steps={n // 2}"), shards, tmp_path / "resumed", log=lambda *a: None)
    assert half["step"] == n // 2 and half["stopped_early"]
    rest = train(fast_cfg(n), shards, tmp_path / "resumed", log=lambda *a: None)
    assert rest["resumed_from"].endswith(f"step_{n // 2:08d}.pt") and rest["step"] == n
    a, b = train_losses(tmp_path / "straight"), train_losses(tmp_path / "resumed")
    assert sorted(a) == sorted(b) == list(range(1, n + 1))
    assert [a[s] for s in a] == [b[s] for s in a]                     # bit-identical curve
    assert len(set(a.values())) > 1                                   # and it is a real curve
    assert straight["param_checksums"] == rest["param_checksums"]
    # the saved config is the resolved one, and a checkpoint names its config
    saved = load_config(tmp_path / "resumed" / "config.yaml")
    assert saved.train.stages[0].iters == n and saved.data.resolution == 16
    c = ck.load_checkpoint(ck.latest_checkpoint(tmp_path / "resumed"))
    assert ck.config_from_checkpoint(c).model.d_model == 32 and c["samples_seen"] == n * 2


def test_nonfinite_step_is_skipped(shards, tmp_path, monkeypatch):
    from hcmodel import losses
    orig = losses.Objective.__call__
    calls = {"n": 0}

    def poisoned(self, pred, batch):
        total, terms = orig(self, pred, batch)
        calls["n"] += 1
        return (total * float("nan") if calls["n"] == 2 else total), terms

    monkeypatch.setattr(losses.Objective, "__call__", poisoned)
    s = train(fast_cfg(3), shards, tmp_path / "nan", log=lambda *a: None)
    assert s["skipped_steps"] == 1 and s["step"] == 3
    recs = [json.loads(line) for line in open(tmp_path / "nan" / "log.jsonl") if '"train"' in line]
    assert [r["skipped_steps"] for r in recs] == [0, 1, 1]
    model_sd = ck.load_checkpoint(ck.latest_checkpoint(tmp_path / "nan"))["model"]
    assert all(torch.isfinite(v).all() for v in model_sd.values())


def test_override_normalisation():
    assert normalize_overrides(["train.lr=1e-4", "model.n_blocks=2", "x.y=abc"]) == \
        ["train.lr=0.0001", "model.n_blocks=2", "x.y=abc"]


def test_cli_train_eval_infer_and_ply(shards, tmp_path):
    from hcmodel.ply import read_ply
    run = tmp_path / "run"
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text("preset: tiny\ntrain:\n  stages: [{iters: 2, resolution: 16}]\n")
    r = CliRunner().invoke(app, ["train", str(shards), "-c", str(cfg_file), "-o", str(run),
                                 *[f"--set={o}" for o in FAST[:-3]], "--set", "train.lr=2e-3",
                                 "data.num_targets=1", "model.n_blocks=1"])
    assert r.exit_code == 0, r.output
    saved = load_config(run / "config.yaml")
    assert saved.train.lr == 0.002 and saved.model.n_blocks == 1 and saved.data.num_targets == 1
    ckpt = ck.latest_checkpoint(run)
    assert ckpt.name == "step_00000002.pt"
    assert (run / "tb").is_dir() and (run / "summary.json").is_file()

    r = CliRunner().invoke(app, ["eval", str(shards), "--ckpt", str(run), "--max-scans", "1"])
    assert r.exit_code == 0, r.output
    assert ("| PSNR ↑ | SSIM ↑ | LPIPS ↓ | mIoU ↑ | mAcc (class mean) ↑ | pixel Acc (all) ↑ | "
            "pixel Acc (foreground) ↑ |") in r.output and "majority-class" in r.output
    m = json.loads((run / "metrics_val.json").read_text())
    assert 0 < m["psnr"] < 60 and 0 <= m["miou"] <= 1 and m["step"] == 2 and m["resolution"] == 16
    assert all(0 <= m[k] <= 1 for k in ("macc", "acc", "acc_fg", "majority_macc", "majority_acc_fg"))

    renders = shards.parent / "renders"
    scan = sorted(p for p in renders.iterdir() if (p / "meta.json").is_file())[0]
    out = tmp_path / "inf"
    r = CliRunner().invoke(app, ["infer", "--ckpt", str(ckpt), "--from-renders", str(scan),
                                 "--views", "full_000", "-o", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "infer.json").read_text())
    assert len(res["views"]) == 11 and math.isfinite(res["psnr"])
    assert (out / "novel" / "rgb_full_003.png").is_file() and (out / "novel" / "seg_full_003.png").is_file()
    cols = read_ply(out / "gaussians.ply")
    n = res["n_gaussians"]
    assert 0 < n <= 16 * 16 and all(len(v) == n for v in cols.values())
    names = list(cols)
    assert names[:6] == ["x", "y", "z", "nx", "ny", "nz"] and names[6:9] == ["f_dc_0", "f_dc_1", "f_dc_2"]
    assert "f_rest_8" in cols and "f_rest_9" not in cols                 # sh degree 1: 3 x 3 rest
    assert {"opacity", "scale_0", "rot_3", "class_id", "feat_7"} <= set(cols)
    assert cols["class_id"].dtype == np.uint8 and cols["class_id"].max() < 28
    q = np.stack([cols[f"rot_{i}"] for i in range(4)], 1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert (1 / (1 + np.exp(-cols["opacity"])) >= 0.005 - 1e-6).all()   # low-opacity ones dropped
    # a plain image + a camera preset (the rig's front view)
    out2 = tmp_path / "inf2"
    r = CliRunner().invoke(app, ["infer", str(scan / "rgb" / "full_000.png"), "--ckpt", str(run),
                                 "--camera", "full_000", "--body-normal", str(out / "input_0.png"),
                                 "-o", str(out2)])
    assert r.exit_code == 0, r.output
    assert (out2 / "gaussians.ply").is_file() and (out2 / "novel" / "sheet.png").is_file()


def test_preset_camera_matches_rig(shards):
    from hcdata.renders import load_scan
    from hcmodel.infer import preset_camera
    scan = load_scan(sorted(p for p in (shards.parent / "renders").iterdir() if (p / "meta.json").is_file())[0])
    for name in ("full_000", "full_003", "full_006"):
        K, w2c = preset_camera(name, 64)
        cam = scan.camera(name)
        np.testing.assert_allclose(w2c[:3, :3].numpy(), cam.w2c[:3, :3], atol=0.05)  # same direction
        np.testing.assert_allclose(K.numpy(), cam.K, rtol=1e-4)
        # camera centres -R^T t: the preset's is on the nominal ring (paper's global scale 1.4
        # x 2 = 2.8 at azimuth 30° per index); the rig starts there and moves the tier back in
        # 4 % steps until the scan fits (hcdata/rig.py), so it is as far or farther, same side
        az = math.radians(30 * int(name[-3:]))
        centre = -(w2c[:3, :3].T @ w2c[:3, 3]).numpy()
        np.testing.assert_allclose(centre, [2.8 * math.sin(az), 0.0, 2.8 * math.cos(az)], atol=1e-5)
        rig_centre = -(cam.w2c[:3, :3].T @ cam.w2c[:3, 3])
        ratio = np.linalg.norm(rig_centre) / np.linalg.norm(centre)
        assert 1.0 - 1e-3 <= ratio <= 1.04 ** 8, (name, centre, rig_centre)
        np.testing.assert_allclose(centre / np.linalg.norm(centre),
                                   rig_centre / np.linalg.norm(rig_centre), atol=0.02)


def test_the_same_run_twice_gives_the_same_weights(shards, tmp_path):
    # two intra-op threads reorder the float accumulations of the rasterizer's backward unless
    # train.deterministic holds (measured: the demo's 600 steps ended at val PSNR 15.9 and 17.3
    # on the same shards before it did); the demo's own settings, 24 steps
    from pathlib import Path

    over = ["train.stages=[{iters: 24, resolution: 32}]", "train.log_every=1", "train.val_every=0",
            "train.image_every=0", "train.ckpt_every=0", "train.progress=false", "data.num_workers=0"]
    demo = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = [train(load_config(demo, over), shards, tmp_path / f"run{k}", log=lambda *a: None) for k in range(2)]
    finally:
        torch.set_num_threads(threads)
    a, b = train_losses(tmp_path / "run0"), train_losses(tmp_path / "run1")
    assert len(a) == 24 and [a[s] for s in sorted(a)] == [b[s] for s in sorted(a)]
    assert runs[0]["param_checksums"] == runs[1]["param_checksums"]
