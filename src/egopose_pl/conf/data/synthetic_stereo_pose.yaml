# Synthetic stereo pose-only samples (data_recipes/synthetic.py --rig stereo --pose-only --out
# ${shards_root}/synthetic_stereo_pose): two views' 2D + cameras + extrinsics, 3D in the device frame, no images;
# for a two-view lifter (conf/lifting_stereo_cpu.yaml) in pose-only mode. A mono lifter reads one view with
# `view: left` (or right) on each source: that view's 2D, the 3D in its camera frame.
data:
  train_sources:
    - {name: synthetic_stereo_pose, shards: ["${shards_root}/synthetic_stereo_pose/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic_stereo_pose, shards: ["${shards_root}/synthetic_stereo_pose/val-*.tar"], augmentation: none}
  test_sources:
    - {name: synthetic_stereo_pose, shards: ["${shards_root}/synthetic_stereo_pose/test-*.tar"], augmentation: none}
