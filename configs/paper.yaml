# The seed paper's training setup (HumanCrafter, "Training Details" + appendix).
# Architecture sizes the paper does not give (width, depth, patch) are hcmodel's defaults.
# DINOv2 ViT-S/14-reg4 weights: set model.dino_weights or env HC_DINO_WEIGHTS.
# LPIPS weights (VGG16 + lpips v0.1 heads): see docs/training.md; this config refuses to run
# without them (loss.lpips_missing: error).
model:
  body_prior: normal
  camera_embedding: true
  use_dino: true
  pixel_align: true
  sh_degree: 3
  scale_min: 0.0005
  scale_max: 0.02
  min_opacity: 0.005
  grad_checkpointing: true
data:
  k_v: 1                       # the paper ablates k_v = 1 and 2
  input_tiers: [full]
  target_tiers: [full, upper, face]
  num_targets: 4
  num_label_views: 2
  num_workers: 8
loss:
  mse: 1.0
  mask: 1.0                    # lambda_m
  lpips: 0.1                   # lambda_p
  dist: 0.5                    # lambda_dist
  seg: 0.5                     # lambda_seg
  lpips_missing: error
train:
  lr: 0.0004                   # peak
  betas: [0.9, 0.95]
  weight_decay: 0.05           # not on norms / biases (1-D parameters)
  warmup_steps: 2000
  schedule: cosine
  stages:                      # 80K iterations at 256², then 20K at 512²
    - {iters: 80000, resolution: 256}
    - {iters: 20000, resolution: 512}
  grad_clip: 1.0
  precision: bf16
  batch_size: 8                # per GPU (8 GPUs in the paper; the batch size is not given)
  log_every: 20
  image_every: 1000
  val_every: 5000
  val_scans: 32
  ckpt_every: 2000
  keep_ckpts: 3
