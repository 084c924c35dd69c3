# Synthetic frames with images for end-to-end training after stage 1 trained on ${shards_root}/synthetic: half of
# each batch from the stage-1 set's training subjects, half from rendered subjects stage 1 never trained on
# (${shards_root}/synthetic_heldout, the demo's), so the lifter also meets stage-1 maps as noisy as a test frame's;
# validated and tested on the stage-1 set's val / test subjects.
data:
  train_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/train-*.tar"], weight: 0.5, augmentation: fisheye,
       use_3d: true}
    - {name: synthetic_heldout, shards: ["${shards_root}/synthetic_heldout/train-*.tar"], weight: 0.5,
       augmentation: fisheye, use_3d: true}
  val_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/val-*.tar"], augmentation: none}
  test_sources:
    - {name: synthetic, shards: ["${shards_root}/synthetic/test-*.tar"], augmentation: none}
