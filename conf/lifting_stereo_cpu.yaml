# Stereo (two-view rig) variant of conf/lifting_cpu.yaml, layered over it: the dual lifter reads both views'
# heatmaps stacked (2 x 15 maps) and gives the pose in the device frame. With a stereo data config (batches with
# a view axis, e.g. UnrealEgo's two fisheye cameras):
#   egopose fit --config conf/lifting_cpu.yaml --config conf/lifting_stereo_cpu.yaml --config conf/data/<stereo>.yaml
# HeatmapReconstructionLogger is left out: its figures draw one view's maps.
trainer:
  default_root_dir: runs/lifting_stereo_cpu
  callbacks:
    - class_path: egopose_pl.callbacks.PoseFigureLogger
      init_args: {every_n_steps: 0, num_samples: 2}
model:
  init_args:
    lifter: {kind: dual, latent_dim: 20, views: 2}
