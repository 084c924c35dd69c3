# Stage 1 alone, paper settings: ResNet-101 (Xavier init) + 2 deconvolutions, 368x368 -> 15 x 47x47.
#   egopose fit --config conf/heatmap.yaml --config conf/data/xr_egopose.yaml
seed_everything: 0
trainer:
  default_root_dir: runs/heatmap
  max_epochs: 3
  precision: 16-mixed
  log_every_n_steps: 50
  callbacks:
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 2000, num_samples: 2}
model:
  class_path: egopose_pl.stages.HeatmapStage
  init_args:
    image_size: ${data.image_size}   # 368 px -> 47x47 heatmaps (4 * ceil(S / 32) - 1)
    heatmap_net: {backbone_depth: 101}
    optim: {lr: 1.0e-3}
data:
  image_size: 368
  batch_size: 16
  num_workers: 8
  batches_per_epoch: 20000
