# Stage 2 alone, paper settings: dual-branch auto-encoder lifting 47x47 heatmaps to 16x3, trained on
# heatmaps rendered from 2D labels with detector-like corruption (pose-only: no images are decoded).
# Stack a data config:  egopose fit --config conf/lifting.yaml --config conf/data/xr_egopose.yaml
seed_everything: 0
# Checkpoints every 5000 steps as the other paper stages (small here: no ResNet unless heatmap_source is stage1).
checkpoint_every_n_steps: 5000
trainer:
  default_root_dir: runs/lifting
  benchmark: true          # cudnn autotuning: fixed input sizes
  precision: bf16-mixed    # no loss scaler (A100 / H100); the lifter's pose decoder runs in float32
  max_epochs: 3
  log_every_n_steps: 50
  callbacks:
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 2000, num_samples: 2}
    - class_path: egopose_pl.callbacks.PoseFigureLogger
      init_args: {every_n_steps: 2000, num_samples: 2}
model:
  class_path: egopose_pl.stages.LiftingStage
  init_args:
    image_size: ${data.image_size}   # 368 px -> 47x47 heatmaps
    lifter:
      kind: dual            # dual | single (paper's ablation) | coordinate (Martinez-style baseline)
      latent_dim: 20
    heatmap_source: pose_only
    loss: {lambda_hm: 1.0e-3, lambda_p: 1.0e-1, lambda_theta: -1.0e-2, lambda_L: 0.5}
    optim: {lr: 1.0e-3}
data:
  pose_only: true
  image_size: 368
  batch_size: 16
  num_workers: 4
  batches_per_epoch: 20000
  augment:  # 3D-supervised: no focal-length change (the lifter never sees the camera, so a zoom moves the 2D
            # while the 3D stays: an ambiguity it cannot resolve); rotation and flip keep 2D and 3D consistent
    fisheye: {zoom_prob: 0.0}
    topdown: {scale_prob: 0.0}
