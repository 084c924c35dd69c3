# EgoPW in the wild (data_recipes/egopw.py --root ROOT --calibration JSON --out ${shards_root}/egopw): training
# only; its 3D is EgoPW's optimised pseudo ground truth (`pseudo_gt: true` in every sample's json).
data:
  train_sources:
    - {name: egopw, shards: ["${shards_root}/egopw/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
