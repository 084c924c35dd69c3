# Stereo (two-view rig) variant of conf/lifting_cpu.yaml, layered over it: the dual lifter reads both views'
# heatmaps stacked (2 x 15 maps) and gives the pose in the device frame. With a stereo data config (batches with
# a view axis, e.g. the synthetic --rig stereo shards or UnrealEgo's two fisheye cameras):
#   egopose fit --config conf/lifting_cpu.yaml --config conf/lifting_stereo_cpu.yaml --config conf/data/synthetic_stereo_pose.yaml
# The figure callbacks are lifting_cpu.yaml's: the heatmap figure stacks one row per view.
trainer:
  default_root_dir: runs/lifting_stereo_cpu
model:
  init_args:
    lifter: {kind: dual, latent_dim: 20, views: 2}
