# COCO person keypoints alone (data_recipes/coco.py --out ${shards_root}/coco): 2D only, front-facing
# crops, top-down augmentation. Useful for the heatmap stage; validation on the COCO val split.
data:
  train_sources:
    - {name: coco, shards: ["${shards_root}/coco/train-*.tar"], weight: 1.0, augmentation: topdown, use_3d: false}
  val_sources:
    - {name: coco, shards: ["${shards_root}/coco/val-*.tar"], augmentation: none, use_3d: false}
