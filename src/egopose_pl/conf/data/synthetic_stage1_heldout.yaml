# The lifter fine-tuned on stage-1 maps of rendered subjects the heatmap stage never trained on (the demo:
# `egopose heatmaps HEATMAP.ckpt ${shards_root}/synthetic_heldout --out ${shards_root}/synthetic_heldout_stage1`),
# so its training maps are as noisy as a test frame's; tested on the stage-1 maps of the stage-1 set's test
# subjects (${shards_root}/synthetic_stage1), the frames every step of the demo's chain is scored on.
data:
  pose_only: true
  # the rendered frames are few: half of each batch from the pose-only samples with rendered detector-like maps
  # keeps the lifter's pose variety (results/demo.md)
  train_sources:
    - {name: synthetic_heldout_stage1, shards: ["${shards_root}/synthetic_heldout_stage1/train-*.tar"], weight: 0.5,
       augmentation: fisheye, use_3d: true, lifter_input: stored}
    - {name: synthetic_pose, shards: ["${shards_root}/synthetic_pose/train-*.tar"], weight: 0.5,
       augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic_heldout_stage1, shards: ["${shards_root}/synthetic_heldout_stage1/val-*.tar"],
       augmentation: none, lifter_input: stored}
  test_sources:
    - {name: synthetic_stage1, shards: ["${shards_root}/synthetic_stage1/test-*.tar"], augmentation: none,
       lifter_input: stored}
