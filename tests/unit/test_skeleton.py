import numpy as np
import pytest

from egopose_pl import skeleton as sk


def test_order_and_sizes():
    assert sk.JOINTS[0] == "Neck" and sk.JOINTS[1] == "Head" and len(sk.JOINTS) == 16
    assert "Head" not in sk.HEATMAP_JOINTS and len(sk.HEATMAP_JOINTS) == 15
    assert sk.JOINTS[15] == "RightToeBase" and sk.JOINTS[8] == "LeftUpLeg"
    assert set(sk.UPPER_BODY) | set(sk.LOWER_BODY) == set(sk.JOINTS)
    assert len(sk.UPPER_BODY) == len(sk.LOWER_BODY) == 8


@pytest.mark.parametrize("order", [sk.JOINTS, sk.HEATMAP_JOINTS])
def test_flip_permutation_swaps_sides_and_is_an_involution(order):
    perm = sk.flip_permutation(order)
    assert np.array_equal(perm[perm], np.arange(len(order)))
    for i, j in enumerate(perm):
        assert sk.mirror_name(order[i]) == order[j]
    assert perm[order.index("LeftHand")] == order.index("RightHand")
    assert perm[order.index("Neck")] == order.index("Neck")


def test_bones_form_a_tree_rooted_at_neck():
    assert len(sk.BONES) == 15 and len(sk.HEATMAP_BONES) == 14
    children = sk.BONES[:, 1]
    assert len(set(children.tolist())) == 15 and sk.ROOT_IDX not in children
    assert (sk.JOINTS.index("LeftArm"), sk.JOINTS.index("LeftForeArm")) in map(tuple, sk.BONES)
    assert (sk.ROOT_IDX, sk.JOINTS.index("RightUpLeg")) in map(tuple, sk.BONES)


def test_coco_map_midpoint_neck_needs_both_shoulders():
    kp = np.zeros((17, 3))
    names = sk.COCO_JOINTS
    kp[names.index("left_shoulder")] = (10, 20, 2)
    kp[names.index("right_shoulder")] = (30, 40, 1)
    kp[names.index("left_ankle")] = (5, 6, 2)
    out = sk.map_keypoints(kp, names, sk.COCO_MAP)
    neck = sk.HEATMAP_JOINTS.index("Neck")
    assert np.allclose(out[neck], (20, 30, 1))  # mean position, lower visibility
    assert np.allclose(out[sk.HEATMAP_JOINTS.index("LeftFoot")], (5, 6, 2))
    assert out[sk.HEATMAP_JOINTS.index("LeftToeBase"), 2] == 0  # COCO has no toes
    kp[names.index("right_shoulder"), 2] = 0
    out = sk.map_keypoints(kp, names, sk.COCO_MAP)
    assert out[neck, 2] == 0 and np.all(out[neck, :2] == 0)


def test_maps_cover_the_expected_joints():
    assert set(sk.MPII_MAP) == set(sk.HEATMAP_JOINTS) - {"LeftToeBase", "RightToeBase"}
    assert set(sk.H36M_MAP) == set(sk.JOINTS) - {"LeftToeBase", "RightToeBase"}
    assert set(sk.CMU_3DSMAX_MAP) == set(sk.JOINTS)
    # MPII right wrist is index 10 in the MPII order
    kp = np.zeros((16, 3))
    kp[10] = (1, 2, 2)
    out = sk.map_keypoints(kp, sk.MPII_JOINTS, sk.MPII_MAP)
    assert np.allclose(out[sk.HEATMAP_JOINTS.index("RightHand")], (1, 2, 2))


def test_map_joints_rejects_wrong_count():
    with pytest.raises(ValueError, match="expected 17"):
        sk.map_joints(np.zeros((16, 2)), sk.COCO_JOINTS, sk.COCO_MAP)
