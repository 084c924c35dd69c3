# End to end, paper settings: HeatmapNet + dual-branch lifter from the two stage checkpoints, fine-tuned
# jointly on mixed batches (2D loss where 2D labels exist, 3D terms only where has_3d).
#   egopose fit --config conf/end_to_end.yaml --config conf/data/xr_egopose_mix.yaml \
#     --model.init_args.heatmap_checkpoint runs/heatmap/checkpoints/best.ckpt \
#     --model.init_args.lifter_checkpoint runs/lifting/checkpoints/best.ckpt
seed_everything: 0
# Checkpoints: last.ckpt (weights + Adam moments) every 5000 steps. Every rank waits while rank 0 writes it: its
# size and save time are measured by `python benchmarks/checkpoint.py [--devices 2]` (docs/benchmarks.md), which
# gives the share of a run each cadence costs; every 500 steps is several percent at an H100's step rate, 5000
# about 1%. A crash then loses at most a few minutes, and a preemption nothing (the SLURM requeue saves an hpc
# checkpoint at the signal).
checkpoint_every_n_steps: 5000
trainer:
  default_root_dir: runs/end_to_end
  benchmark: true          # cudnn autotuning: fixed input sizes
  precision: bf16-mixed    # no loss scaler (A100 / H100); the lifter's pose decoder runs in float32
  max_epochs: 1
  log_every_n_steps: 50
  callbacks:
    - class_path: egopose_pl.callbacks.ChannelsLast   # NHWC weights for the channels-last images
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 2000, num_samples: 2}
    - class_path: egopose_pl.callbacks.PoseFigureLogger
      init_args: {every_n_steps: 2000, num_samples: 2}
model:
  class_path: egopose_pl.stages.EndToEnd
  init_args:
    heatmap_checkpoint: runs/heatmap/checkpoints/best.ckpt
    lifter_checkpoint: runs/lifting/checkpoints/best.ckpt
    image_size: ${data.image_size}
    heatmap_net: {backbone_depth: 101}
    lifter: {kind: dual}
    # lambda_2d x per-sample heatmap SSE ~ the 3D terms: the CPU measurement (0.0037 at 31x31, sigma 2;
    # conf/end_to_end_cpu.yaml) scaled by the squared-error energy of a Gaussian, which grows with sigma^2
    # and not with the grid: 0.004 x (2 / 1.5)^2 = 0.007. Not measured at this size (no GPU run here)
    lambda_2d: 0.007
    optim: {lr: 1.0e-4}
data:
  image_size: 368
  batch_size: 16
  num_workers: 8
  batches_per_epoch: 20000
  augment:  # 3D-supervised: no focal-length change (the lifter never sees the camera, so a zoom moves the 2D
            # while the 3D stays: an ambiguity it cannot resolve); rotation and flip keep 2D and 3D consistent
    fisheye: {zoom_prob: 0.0}
    topdown: {scale_prob: 0.0}
