# Synthetic egocentric frames with images (data_recipes/synthetic.py --out ${shards_root}/synthetic).
data:
  train_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/val-*.tar"], augmentation: none}
  test_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/test-*.tar"], augmentation: none}
