# Synthetic frames with a trained heatmap network's maps stored in every sample (heatmaps.npy), for the lifting
# stage at pose-only speed on real stage-1 output:
#   egopose heatmaps HEATMAP.ckpt ${shards_root}/synthetic --out ${shards_root}/synthetic_stage1
#   egopose fit --config conf/lifting_cpu.yaml --config conf/data/synthetic_stage1.yaml --shards_root ...
# The heatmap network's input side must give the lifter's heatmap side (conf/lifting_cpu.yaml: 256 px -> 31x31).
data:
  pose_only: true
  # the rendered frames are few (the demo: 700 training frames of 7 subjects): alone they narrow the
  # lifter's pose variety (demo test MPJPE 208.7 mm against 175.9 before fine-tuning), so half of each
  # batch comes from the pose-only samples with rendered detector-like maps (177.4 mm; README "The demo")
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
