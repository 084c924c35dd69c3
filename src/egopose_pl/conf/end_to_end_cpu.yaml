# CPU-sized end to end: ResNet-18 at 256 px + the dual lifter, from the two CPU stage checkpoints.
#   egopose fit --config conf/end_to_end_cpu.yaml --config conf/data/synthetic.yaml
seed_everything: 0
checkpoint_every_n_steps: 50
trainer:
  default_root_dir: runs/end_to_end_cpu
  accelerator: cpu
  devices: 1
  max_epochs: 4  # 4 x 25 steps, validated after each: the best of four is kept
  log_every_n_steps: 10
  num_sanity_val_steps: 0
  callbacks:
    - class_path: egopose_pl.callbacks.HeatmapReconstructionLogger
      init_args: {every_n_steps: 0, num_samples: 2}
    - class_path: egopose_pl.callbacks.PoseFigureLogger
      init_args: {every_n_steps: 0, num_samples: 2}
model:
  class_path: egopose_pl.stages.EndToEnd
  init_args:
    heatmap_checkpoint: runs/heatmap_cpu/checkpoints/best.ckpt
    lifter_checkpoint: runs/lifting_cpu/checkpoints/best.ckpt
    image_size: ${data.image_size}
    heatmap_net: {backbone_depth: 18}
    lifter: {kind: dual}
    # lambda_2d x per-sample heatmap SSE ~ the 3D terms at the start of fine-tuning (benchmarks/loss_balance.py,
    # by loss value and by gradient norm on stage 1); the 2D term the larger on stage 1 (results/demo.md)
    lambda_2d: 0.004
    # stage 1's BatchNorm statistics kept: batches of 8 are too few to re-estimate them; it narrowed the spread
    # over seeds (results/demo.md)
    freeze_batchnorm: true
    optim: {lr: 1.0e-4, warmup_steps: 20}  # fresh Adam moments on warm-started stages
data:
  image_size: 256
  sigma: 2.0
  batch_size: 8
  num_workers: 1
  batches_per_epoch: 25
  shuffle_buffer: 200
  augment:  # 3D-supervised: no focal-length change (the lifter never sees the camera, so a zoom moves the 2D
            # while the 3D stays: an ambiguity it cannot resolve); rotation and flip keep 2D and 3D consistent
    fisheye: {zoom_prob: 0.0}
    topdown: {scale_prob: 0.0}
