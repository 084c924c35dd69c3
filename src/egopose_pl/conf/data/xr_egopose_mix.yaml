# xR-EgoPose 3D frames mixed with 2D-only COCO and MPII people (lambda_p off for them), 0.7 / 0.2 / 0.1.
# Evaluation on xR-EgoPose only.
data:
  train_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/train-*.tar"], weight: 0.7, augmentation: fisheye, use_3d: true}
    - {name: coco, shards: ["${shards_root}/coco/train-*.tar"], weight: 0.2, augmentation: topdown, use_3d: false}
    - {name: mpii, shards: ["${shards_root}/mpii/train-*.tar"], weight: 0.1, augmentation: topdown, use_3d: false}
  val_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/val-*.tar"], augmentation: none}
  test_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/test-*.tar"], augmentation: none}
