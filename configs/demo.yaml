# CPU demo on the built-in synthetic humans (hcmodel.data.sample_shards: 6 scans rendered at 64²):
# the tiny preset at 32², ~1.5 minutes of training on 2 cores. Measured numbers: docs/training.md / tests/test_learns.py.
# Differences from the paper's setup, and why:
#   model.scale_max 0.1   at 32² one pixel spans ~0.06 world units; the paper's 0.02 (for 256-512²)
#                         leaves holes between pixel-aligned Gaussians
#   lr 1.5e-3, 20 warm-up, 600 steps instead of 100K (lr 3e-3 learns less in the same steps: measured)
#   loss.dist 0           the tiny preset's DINO is a random stand-in: its features are noise
#   loss.mask 2, seg 2    faster silhouettes and labels in a short run (k_s = 3 labelled targets)
#   targets: full tier    inputs and targets from the full-body ring (upper/face need more pixels)
preset: tiny
model:
  scale_max: 0.1
data:
  resolution: 32
  target_tiers: [full]
  num_targets: 1
  num_label_views: 3
  num_workers: 1
loss:
  mask: 2.0
  seg: 2.0
  dist: 0.0
  lpips: 0.0
train:
  lr: 0.0015
  warmup_steps: 20
  stages: [{iters: 600, resolution: 32}]
  batch_size: 2
  log_every: 10
  image_every: 50
  val_every: 200
  val_scans: 0
  ckpt_every: 200
