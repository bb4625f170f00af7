"""It learns: configs/demo.yaml on the built-in synthetic humans, CPU, about two minutes.

6 synthetic scans rendered at 64², 4 train / 2 val, trained and evaluated at 32², val =
held-out scans, targets = 11 non-input full-body views per scan, labels = the garment-aware
pre-labels (hcmodel.data.auto_labels). The run is pinned to one CPU thread: with several, the
rasterizer's threaded scatter-adds make runs differ between processes (a short run amplifies
that, and thresholds under "the worst of five runs" were flaky by design). With one thread a
run is bit-identical: seed 0 twice gave PSNR 17.0235 dB and mIoU 0.14555 both times.

Measured (600 steps, 118-146 s of training on this 2-core machine with the other core busy):
untrained PSNR 12.60 dB; seeds 0 / 1 / 2 after training: PSNR 17.02 / 16.94 / 16.99 dB
(+4.3 to +4.5 dB), mIoU 0.146 / 0.141 / 0.131 against 0.062 for the majority class
(2.1-2.4x), pixel accuracy 0.757 / 0.756 / 0.766 against 0.679. The thresholds keep a wide
margin below all three (other CPUs and BLAS builds round differently): +2.5 dB and 1.6x.
"""
from pathlib import Path

import pytest
import torch

from hcmodel.config import load_config
from hcmodel.evaluate import evaluate, evaluate_model
from hcmodel.train import seed_everything, train

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
PSNR_GAIN_DB = 2.5          # measured +4.3 to +4.5 dB (seeds 0-2, one thread)
MIOU_OVER_MAJORITY = 1.6    # measured 2.1x to 2.4x


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    from hcmodel.data import sample_shards
    return sample_shards(tmp_path_factory.getbasetemp() / "hcmodel_samples", n_scans=6, size=64)


@pytest.fixture
def one_thread():
    """Bit-identical training runs (see the module docstring)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_demo_config_learns(shards, tmp_path, one_thread):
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
