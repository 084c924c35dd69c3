# End to end, paper settings: HeatmapNet + dual-branch lifter from the two stage checkpoints, fine-tuned
# jointly on mixed batches (2D loss where 2D labels exist, 3D terms only where has_3d).
#   egopose fit --config conf/end_to_end.yaml --config conf/data/xr_egopose_mix.yaml \
#     --model.init_args.heatmap_checkpoint runs/heatmap/checkpoints/best.ckpt \
#     --model.init_args.lifter_checkpoint runs/lifting/checkpoints/best.ckpt
seed_everything: 0
trainer:
  default_root_dir: runs/end_to_end
  max_epochs: 1
  precision: 16-mixed
  log_every_n_steps: 50
  callbacks:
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
