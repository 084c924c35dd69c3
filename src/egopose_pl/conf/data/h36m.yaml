# Human3.6M (data_recipes/h36m.py --protocol 1 --out ${shards_root}/h36m): front-facing pinhole crops
# with 3D (toes masked), top-down augmentation (a lens with tangential distortion cannot be rotated).
# Protocol 1 tests on S9 + S11 every 64th frame; add COCO + MPII 2D as in the paper's Table 3 with
# conf/data/h36m_mix.yaml.
data:
  train_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/train-*.tar"], weight: 1.0, augmentation: topdown, use_3d: true}
  val_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/test-*.tar"], augmentation: none}
  test_sources:
    - {name: h36m, shards: ["${shards_root}/h36m/test-*.tar"], augmentation: none}
