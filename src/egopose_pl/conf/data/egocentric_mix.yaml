# Train on xR-EgoPose (synthetic, Kannala-Brandt lens) + EgoPW (real, ocam lens, pseudo 3D), validate on
# xR-EgoPose, test on the real Mo2Cap2 and SceneEgo test sets. The 0.7 / 0.3 weights are a starting point, not
# tuned. Per-dataset official numbers: `egopose evaluate CKPT SHARDS --protocol mo2cap2|sceneego`.
data:
  train_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/train-*.tar"], weight: 0.7, augmentation: fisheye, use_3d: true}
    - {name: egopw, shards: ["${shards_root}/egopw/train-*.tar"], weight: 0.3, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: xr_egopose, shards: ["${shards_root}/xr_egopose/val-*.tar"], augmentation: none}
  test_sources:
    - {name: mo2cap2, shards: ["${shards_root}/mo2cap2/test-*.tar"], augmentation: none}
    - {name: sceneego, shards: ["${shards_root}/sceneego/test-*.tar"], augmentation: none}
