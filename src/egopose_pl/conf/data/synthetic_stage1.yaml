# Synthetic frames with a trained heatmap network's maps stored in every sample (heatmaps.npy), for the lifting
# stage at pose-only speed on real stage-1 output:
#   egopose heatmaps HEATMAP.ckpt ${shards_root}/synthetic --out ${shards_root}/synthetic_stage1
#   egopose fit --config conf/lifting_cpu.yaml --config conf/data/synthetic_stage1.yaml --shards_root ...
# The heatmap network's input side must give the lifter's heatmap side (conf/lifting_cpu.yaml: 256 px -> 31x31).
data:
  pose_only: true
  # the rendered frames are few: alone they narrow the lifter's pose variety, so half of each batch comes from
  # the pose-only samples with rendered detector-like maps (results/demo.md)
  train_sources:
    - {name: synthetic_stage1, shards: ["${shards_root}/synthetic_stage1/train-*.tar"], weight: 0.5,
       augmentation: fisheye, use_3d: true, lifter_input: stored}
    - {name: synthetic_pose, shards: ["${shards_root}/synthetic_pose/train-*.tar"], weight: 0.5,
       augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic_stage1, shards: ["${shards_root}/synthetic_stage1/val-*.tar"], augmentation: none,
       lifter_input: stored}
  test_sources:
    - {name: synthetic_stage1, shards: ["${shards_root}/synthetic_stage1/test-*.tar"], augmentation: none,
       lifter_input: stored}
