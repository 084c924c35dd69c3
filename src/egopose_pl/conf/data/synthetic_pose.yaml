# Synthetic pose-only samples (data_recipes/synthetic.py --pose-only --out ${shards_root}/synthetic_pose):
# 2D + 3D + camera, no images; for the lifting stage in pose-only mode.
data:
  train_sources:
    - {name: synthetic_pose, shards: ["${shards_root}/synthetic_pose/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic_pose, shards: ["${shards_root}/synthetic_pose/val-*.tar"], augmentation: none}
  test_sources:
    - {name: synthetic_pose, shards: ["${shards_root}/synthetic_pose/test-*.tar"], augmentation: none}
