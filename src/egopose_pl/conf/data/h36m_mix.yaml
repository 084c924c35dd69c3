# Human3.6M 3D mixed with COCO + MPII 2D-only samples (paper Table 3: 67.9 -> 53.4 mm).
data:
  train_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/train-*.tar"], weight: 0.6, augmentation: topdown, use_3d: true}
    - {name: coco, shards: ["${shards_root}/coco/train-*.tar"], weight: 0.25, augmentation: topdown, use_3d: false}
    - {name: mpii, shards: ["${shards_root}/mpii/train-*.tar"], weight: 0.15, augmentation: topdown, use_3d: false}
  val_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/test-*.tar"], augmentation: none}
  test_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/test-*.tar"], augmentation: none}
