# CPU-sized stage 2: same model at 256 px / 31x31 heatmaps, a few hundred steps (runs in minutes on 2 cores).
#   egopose fit --config conf/lifting_cpu.yaml --config conf/data/synthetic_pose.yaml
seed_everything: 0
checkpoint_every_n_steps: 100
trainer:
  default_root_dir: runs/lifting_cpu
  accelerator: cpu
  devices: 1
  max_epochs: 4
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  callbacks:
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 0, num_samples: 2}
    - class_path: egopose_pl.callbacks.PoseFigureLogger
      init_args: {every_n_steps: 0, num_samples: 2}
model:
  class_path: egopose_pl.stages.LiftingStage
  init_args:
    image_size: ${data.image_size}   # 256 px -> 31x31 heatmaps
    lifter: {kind: dual, latent_dim: 20}
    heatmap_source: pose_only
    optim: {lr: 1.0e-3}
data:
  pose_only: true
  image_size: 256
  sigma: 2.0
  batch_size: 32
  num_workers: 1
  batches_per_epoch: 100
  shuffle_buffer: 500
  augment:  # 3D-supervised: no focal-length change (the lifter never sees the camera, so a zoom moves the 2D
            # while the 3D stays: an ambiguity it cannot resolve); rotation and flip keep 2D and 3D consistent
    fisheye: {zoom_prob: 0.0}
    topdown: {scale_prob: 0.0}
