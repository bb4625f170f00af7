"""It learns: configs/demo.yaml on the built-in synthetic humans, CPU, about two minutes.

Measured on this 2-core machine (6 synthetic scans rendered at 64², 4 train / 2 val, trained and
evaluated at 32², val = held-out scans, targets = 11 non-input full-body views per scan):
600 steps, ~90 s of training when the machine is not shared. The untrained model gives PSNR
12.60 dB and mIoU 0.014; predicting the majority class (Background) everywhere gives mIoU
0.047 and pixel accuracy 0.712. Five runs after training (CPU runs are not bit-identical
between processes: threaded scatter-adds in the rasterizer, and a short run amplifies that):
PSNR 15.19 / 16.22 / 16.82 / 16.94 / 16.97 dB, mIoU 0.063 / 0.108 / 0.123 / 0.127 / 0.123,
accuracy 0.717 / 0.813 / 0.864 / 0.855 / 0.864. Thresholds sit below the worst run:
+2 dB PSNR and mIoU above 1.25x the majority baseline.
"""
from pathlib import Path

import pytest

from hcmodel.config import load_config
from hcmodel.evaluate import evaluate, evaluate_model
from hcmodel.train import seed_everything, train

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
PSNR_GAIN_DB = 2.0          # measured +2.6 to +4.4 dB
MIOU_OVER_MAJORITY = 1.25   # measured 1.34x to 2.7x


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
    assert after["acc"] > after["majority_acc"]
