# MPII (data_recipes/mpii.py --out ${shards_root}/mpii): 2D only, front-facing crops, top-down augmentation.
data:
  train_sources:
    - {name: mpii, shards: ["${shards_root}/mpii/train-*.tar"], weight: 1.0, augmentation: topdown, use_3d: false}
  val_sources:
    - {name: mpii, shards: ["${shards_root}/mpii/val-*.tar"], augmentation: none, use_3d: false}
