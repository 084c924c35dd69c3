# SceneEgo (data_recipes/sceneego.py --root ROOT --calibration fisheye.calibration_05_08.json
# --out ${shards_root}/sceneego): train jian1 jian2 diogo1 diogo2 pranay2, test new_jian1 new_jian2 new_diogo1
# new_diogo2 (there is no validation split: validation reads the test sequences). Official numbers:
# `egopose evaluate CKPT ${shards_root}/sceneego/test-*.tar --protocol sceneego`.
data:
  train_sources:
    - {name: sceneego, shards: ["${shards_root}/sceneego/train-*.tar"], weight: 1.0, augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: sceneego, shards: ["${shards_root}/sceneego/test-*.tar"], augmentation: none}
  test_sources:
    - {name: sceneego, shards: ["${shards_root}/sceneego/test-*.tar"], augmentation: none}
