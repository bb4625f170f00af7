"""It learns: configs/demo.yaml on the built-in synthetic humans, CPU, about two minutes.

Measured on this 2-core machine (6 synthetic scans rendered at 64², 4 train / 2 val, trained and
evaluated at 32², val = held-out scans, targets = 11 non-input full-body views per scan):
300 steps, ~86 s of training when the machine is not shared. Measured once (the CPU run is
deterministic for a given thread count): novel-view PSNR 9.66 -> 14.82 dB (+5.2); mIoU on the
held-out scans' labelled views 0.0547 vs 0.0475 for the majority class (Background) everywhere
(1.15x; pixel accuracy 0.725 vs 0.712). Segmentation starts beating the majority only after
~250 steps (at 200 steps it is at the baseline), hence 300. Thresholds: +3 dB and 1.05x.
"""
from pathlib import Path

import pytest
import torch

from hcmodel.config import load_config
from hcmodel.evaluate import evaluate, evaluate_model
from hcmodel.train import seed_everything, train

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
PSNR_GAIN_DB = 3.0          # measured +5.2 dB
MIOU_OVER_MAJORITY = 1.05   # measured 1.15x


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


@pytest.mark.slow
def test_demo_config_learns(shards, tmp_path):
    cfg = load_config(DEMO, ["train.progress=false", "train.val_every=0", "train.image_every=0"])
    # the untrained model is the one train() starts from (same seed, same init)
    from hcmodel.network import HumanCrafter
    seed_everything(cfg.train.seed)
    before = evaluate_model(HumanCrafter(cfg), cfg, shards, "val")
    summary = train(cfg, shards, tmp_path / "run", log=lambda *a: None)
    assert summary["skipped_steps"] == 0 and not summary["stopped_early"]
    after = evaluate(tmp_path / "run", shards, "val", log=lambda *a: None)
    print(f"\nPSNR {before['psnr']:.2f} -> {after['psnr']:.2f} dB; mIoU {before['miou']:.3f} -> "
          f"{after['miou']:.3f} (majority-class {after['majority_miou']:.3f}); "
          f"Acc {after['acc']:.3f} (majority {after['majority_acc']:.3f})")
    assert after["psnr"] > before["psnr"] + PSNR_GAIN_DB
    assert after["miou"] > after["majority_miou"] * MIOU_OVER_MAJORITY
