# Stage 1 alone, paper settings: ResNet-101 (Xavier init) + 2 deconvolutions, 368x368 -> 15 x 47x47.
#   egopose fit --config conf/heatmap.yaml --config conf/data/xr_egopose.yaml
seed_everything: 0
# Checkpoints: last.ckpt (weights + Adam moments) every 5000 steps. Every rank waits while rank 0 writes it: its
# size and save time are measured by `python benchmarks/checkpoint.py [--devices 2]` (docs/benchmarks.md), which
# gives the share of a run each cadence costs; every 500 steps is several percent at an H100's step rate, 5000
# about 1%. A crash then loses at most a few minutes, and a preemption nothing (the SLURM requeue saves an hpc
# checkpoint at the signal).
checkpoint_every_n_steps: 5000
trainer:
  default_root_dir: runs/heatmap
  benchmark: true          # cudnn autotuning: fixed input sizes
  precision: bf16-mixed    # no loss scaler (A100 / H100); the lifter's pose decoder runs in float32
  max_epochs: 3
  log_every_n_steps: 50
  callbacks:
    - class_path: egopose_pl.callbacks.ChannelsLast   # NHWC weights for the channels-last images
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
