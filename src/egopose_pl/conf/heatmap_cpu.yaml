# CPU-sized stage 1: ResNet-18 at 256 px -> 31x31 heatmaps, 400 steps (~5 min on 2 cores).
#   egopose fit --config conf/heatmap_cpu.yaml --config conf/data/synthetic.yaml
seed_everything: 0
checkpoint_every_n_steps: 50
trainer:
  default_root_dir: runs/heatmap_cpu
  accelerator: cpu
  devices: 1
  max_epochs: 8
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  callbacks:
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 0, num_samples: 2}
model:
  class_path: egopose_pl.stages.HeatmapStage
  init_args:
    image_size: ${data.image_size}   # 256 px -> 31x31 heatmaps
    heatmap_net: {backbone_depth: 18}
    optim: {lr: 1.0e-3}
data:
  image_size: 256
  sigma: 2.0               # heatmap px; the coarse 31x31 grid learns much faster than with 1.5
  batch_size: 8
  num_workers: 1
  batches_per_epoch: 50
  shuffle_buffer: 200
