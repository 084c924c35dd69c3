# xR-EgoPose (data_recipes/xr_egopose.py --root ROOT --out ${shards_root}/xr_egopose): official
# character splits, 800 crop on the principal point resized to 368.
data:
  train_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/val-*.tar"], augmentation: none}
  test_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/test-*.tar"], augmentation: none}
