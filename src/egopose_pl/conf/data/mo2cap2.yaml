# Mo2Cap2 test set (data_recipes/mo2cap2.py --root TestSet --calibration JSON --out ${shards_root}/mo2cap2):
# test only (the paper's Table 5), weipeng_studio + olek_outdoor, MPI pipeline (ocam lens, 1024 crop -> 256).
# `egopose test` scores our 16-joint metrics (Head unknown); the official numbers come from
# `egopose evaluate CKPT ${shards_root}/mo2cap2 --protocol mo2cap2`.
data:
  test_sources:
    - {name: mo2cap2, shards: ["${shards_root}/mo2cap2/test-*.tar"], augmentation: none}
