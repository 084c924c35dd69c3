"""The Mo2Cap2 protocol (protocols.py) on hand-checkable poses."""

import json

import numpy as np
import pytest

from egopose_pl import skeleton as sk
from egopose_pl.evaluation import protocols as P

RNG = np.random.default_rng(0)
POSE = RNG.uniform(-0.5, 0.5, (15, 3))  # a Mo2Cap2-order pose in metres, no three joints collinear


def test_mo2cap2_joints_map_onto_ours_by_name():
    ours = np.arange(16, dtype=float)[None, :, None].repeat(3, -1)  # joint i holds i
    got = [sk.JOINTS[int(i)] for i in P.to_mo2cap2(ours)[0, :, 0]]
    assert got == ["Neck", "RightArm", "RightForeArm", "RightHand", "LeftArm", "LeftForeArm", "LeftHand",
                   "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase", "LeftUpLeg", "LeftLeg", "LeftFoot",
                   "LeftToeBase"]
    assert "Head" not in sk.MO2CAP2_MAP  # no Head in Mo2Cap2: a Mo2Cap2 sample marks it unknown
    pose16, known = sk.map_joints(POSE, sk.MO2CAP2_JOINTS, sk.MO2CAP2_MAP, sk.JOINTS)
    assert known.tolist() == [n != "Head" for n in sk.JOINTS]
    assert np.allclose(P.to_mo2cap2(pose16[None])[0], POSE, atol=1e-7)
    # the parents are the same tree as ours, by name (our Arm / UpLeg hang from Neck, theirs hips from shoulders)
    names = sk.MO2CAP2_JOINTS
    assert names[sk.MO2CAP2_PARENTS[names.index("left_elbow")]] == "left_shoulder"
    assert names[sk.MO2CAP2_PARENTS[names.index("right_toe")]] == "right_ankle"


def test_translation_counts_in_mpjpe_not_in_pa():
    pred = POSE + [0.01, 0.0, 0.0]  # every joint 10 mm off
    r = P.mo2cap2_errors(pred[None], POSE[None])
    assert r["mpjpe_mm"] == pytest.approx(10.0) and r["mpjpe_upper_mm"] == pytest.approx(10.0)
    assert r["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6) and r["samples"] == 1


def test_upper_is_joints_0_to_6_lower_7_to_14():
    pred = POSE.copy()
    pred[7:] += [0.0, 0.015, 0.0]  # the legs 15 mm down
    r = P.mo2cap2_errors(pred[None], POSE[None])
    assert r["mpjpe_upper_mm"] == pytest.approx(0.0) and r["mpjpe_lower_mm"] == pytest.approx(15.0)
    assert r["mpjpe_mm"] == pytest.approx(15.0 * 8 / 15)


def test_procrustes_scale_is_an_option():
    target = POSE - POSE.mean(0)  # centroid at the origin
    pred = 2.0 * target
    with_scale = P.mo2cap2_errors(pred[None], target[None])
    rigid = P.mo2cap2_errors(pred[None], target[None], scale=False)
    assert with_scale["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)  # the authors' default: scale fitted
    # rigid: R = I, t = 0 (both centred, covariance 2 X^T X is symmetric), error_j = |2 x_j - x_j| = |x_j|
    assert rigid["pa_mpjpe_mm"] == pytest.approx(1000 * np.linalg.norm(target, axis=-1).mean())


def test_rescale_bones_keeps_directions_and_sets_lengths():
    lengths = np.arange(15) * 0.01  # bone ending at joint j: j cm
    out = P.rescale_bones(POSE[None], lengths)[0]
    assert np.allclose(out[0], POSE[0])
    for j, p in enumerate(sk.MO2CAP2_PARENTS[1:], start=1):
        bone, ref = out[j] - out[p], POSE[j] - POSE[p]
        assert np.linalg.norm(bone) == pytest.approx(j * 0.01)
        assert np.allclose(bone / np.linalg.norm(bone), ref / np.linalg.norm(ref))


def test_ba_mpjpe_ignores_bone_lengths_pa_does_not():
    pred = POSE.copy()
    wrist, elbow = sk.MO2CAP2_JOINTS.index("right_wrist"), sk.MO2CAP2_JOINTS.index("right_elbow")
    pred[wrist] = pred[elbow] + 2.0 * (POSE[wrist] - POSE[elbow])  # a forearm twice as long
    r = P.mo2cap2_errors(pred[None], POSE[None], bone_lengths=POSE)  # reference: the ground truth's own bones
    assert r["pa_mpjpe_mm"] > 1.0 and r["ba_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
    assert "ba_mpjpe_mm" not in P.mo2cap2_errors(pred[None], POSE[None])


def test_per_action_and_frames_without_one():
    target = np.stack([POSE, POSE, POSE])
    pred = target + np.array([[0.01, 0, 0], [0.03, 0, 0], [0.05, 0, 0]])[:, None]
    r = P.mo2cap2_errors(pred, target, ["walking", "sitting", None])
    assert r["mpjpe_mm"] == pytest.approx(30.0) and r["samples"] == 3
    assert set(r["per_action"]) == {"walking", "sitting"}
    assert r["per_action"]["walking"]["mpjpe_mm"] == pytest.approx(10.0)
    assert r["per_action"]["sitting"]["mpjpe_mm"] == pytest.approx(30.0)
    assert r["per_action"]["sitting"]["samples"] == 1


def test_reference_bone_lengths_forms():
    lengths = P.reference_bone_lengths(POSE)
    assert lengths[0] == 0 and lengths[2] == pytest.approx(np.linalg.norm(POSE[2] - POSE[1]))
    assert np.allclose(P.reference_bone_lengths(lengths[1:]), lengths)
    with pytest.raises(ValueError, match="shape"):
        P.reference_bone_lengths(np.zeros((16, 3)))
    with pytest.raises(ValueError, match=r"\(N, 15, 3\)"):
        P.mo2cap2_errors(np.zeros((1, 16, 3)), np.zeros((1, 16, 3)))


def test_sceneego_groups_by_sequence_with_the_same_metrics(tmp_path):
    target = np.stack([POSE, POSE])
    pred = target + np.array([[0.01, 0, 0], [0.03, 0, 0]])[:, None]
    r = P.mo2cap2_errors(pred, target, ["new_jian1", "new_diogo1"], group=P.PROTOCOL_GROUPS["sceneego"])
    assert "per_action" not in r and set(r["per_sequence"]) == {"new_jian1", "new_diogo1"}
    assert r["per_sequence"]["new_diogo1"]["mpjpe_mm"] == pytest.approx(30.0)
    assert r["mpjpe_mm"] == pytest.approx(P.mo2cap2_errors(pred, target)["mpjpe_mm"])
    paths = P.write_protocol_report(r, tmp_path, "t", "sceneego")
    assert paths["md"].name == "sceneego.md" and "| sequence | samples |" in paths["md"].read_text()
    assert "| new_diogo1 | 1 | 30.0 |" in paths["md"].read_text()


def test_h36m_from_our_joints_by_name_pelvis_between_the_hips():
    ours = RNG.uniform(-0.5, 0.5, (1, 16, 3))
    h36m, known = P.to_h36m(ours)
    assert [n for n, k in zip(sk.H36M_JOINTS, known) if not k] == ["spine", "neck_base"]
    for mine, theirs in (("Neck", "thorax"), ("Head", "head"), ("LeftHand", "L_wrist"), ("RightFoot", "R_foot")):
        assert np.allclose(h36m[0, sk.H36M_JOINTS.index(theirs)], ours[0, sk.JOINTS.index(mine)])
    hips = ours[0, [sk.JOINTS.index("LeftUpLeg"), sk.JOINTS.index("RightUpLeg")]]
    assert np.allclose(h36m[0, sk.H36M_JOINTS.index("pelvis")], hips.mean(0))


def test_h36m_protocols_pelvis_relative_and_procrustes():
    target = RNG.uniform(-0.5, 0.5, (2, 17, 3))
    shifted = target + [0.3, -0.2, 1.0]  # a translation: nothing after moving onto the pelvis
    r = P.h36m_errors(shifted, target, ["Walking", "Eating"])
    assert r["mpjpe_mm"] == pytest.approx(0.0, abs=1e-9) and r["samples"] == 2
    pred = target.copy()
    pred[1, 5] += [0.0, 0.017, 0.0]  # one joint of the Eating frame 17 mm off
    r = P.h36m_errors(pred, target, ["Walking", "Eating"])
    assert r["per_action"]["Eating"]["mpjpe_mm"] == pytest.approx(1.0) and r["per_action"]["Walking"]["mpjpe_mm"] == 0
    assert r["mean_over_actions"]["mpjpe_mm"] == pytest.approx(0.5)
    scored = np.ones(17, bool)
    scored[[7, 9]] = False  # spine, neck_base: averaged over the other 15
    assert P.h36m_errors(pred, target, ["Walking", "Eating"], scored)["per_action"]["Eating"]["mpjpe_mm"] == \
        pytest.approx(17.0 / 15)
    scaled = 1.5 * (target - target[:, :1])  # a similarity: protocol 2 removes it, protocol 1 does not
    r = P.h36m_errors(scaled, target, ["Walking", "Eating"])
    assert r["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6) and r["mpjpe_mm"] > 10


def test_unrealego_joints_are_ours_by_name():
    assert len(sk.UNREALEGO_JOINTS) == 16 and set(sk.UNREALEGO_MAP) == set(sk.JOINTS)
    assert sorted(sk.UNREALEGO_MAP.values()) == sorted(sk.UNREALEGO_JOINTS)
    for ours, theirs in (("Neck", "neck_01"), ("LeftArm", "upperarm_l"), ("RightForeArm", "lowerarm_r"),
                         ("LeftHand", "hand_l"), ("RightUpLeg", "thigh_r"), ("LeftLeg", "calf_l"),
                         ("RightFoot", "foot_r"), ("LeftToeBase", "ball_l")):
        assert sk.UNREALEGO_MAP[ours] == theirs


def _similarity_reference(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """One (16, 3) frame similarity-aligned onto its target, written out step by step (Umeyama)."""
    mu_p, mu_t = pred.mean(0), target.mean(0)
    p0, t0 = pred - mu_p, target - mu_t
    u, _, vt = np.linalg.svd(p0.T @ t0)
    z = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rot = vt.T @ z @ u.T
    scale = np.trace(rot @ p0.T @ t0) / (p0 ** 2).sum()
    return scale * p0 @ rot.T + mu_t


def test_unrealego_protocol_mpjpe_pa_per_category(tmp_path):
    target = RNG.uniform(-0.6, 0.6, (5, 16, 3))  # pelvis-relative, metres
    actions = ["dancing", "dancing", "dancing", "golf", "golf"]
    pred = target.copy()
    pred[0, 3] += [0.032, 0.0, 0.0]  # one joint of a dancing frame 32 mm off: 2 mm over its 16 joints
    r = P.unrealego_errors(pred, target, actions)
    assert r["samples"] == 5 and r["mpjpe_mm"] == pytest.approx(2.0 / 5)
    assert r["per_action"]["dancing"]["samples"] == 3 and r["per_action"]["dancing"]["mpjpe_mm"] == pytest.approx(2 / 3)
    assert r["per_action"]["golf"]["mpjpe_mm"] == 0 and r["mean_over_actions"]["mpjpe_mm"] == pytest.approx(1.0 / 3)
    # PA-MPJPE: per-frame similarity Procrustes, as written out step by step
    noisy = target * 1.2 + RNG.normal(0, 0.02, target.shape)
    r = P.unrealego_errors(noisy, target, actions)
    want = [np.linalg.norm(_similarity_reference(noisy[i], target[i]) - target[i], axis=1).mean() * 1000
            for i in range(5)]
    assert r["pa_mpjpe_mm"] == pytest.approx(np.mean(want), rel=1e-9)
    assert r["per_action"]["golf"]["pa_mpjpe_mm"] == pytest.approx(np.mean(want[3:]), rel=1e-9)
    assert r["mpjpe_mm"] > 2 * r["pa_mpjpe_mm"]  # the scale counts in MPJPE only
    with pytest.raises(ValueError, match=r"must both be \(N, 16, 3\)"):
        P.unrealego_errors(pred[:, :15], target[:, :15], actions)
    with pytest.raises(ValueError, match="4 action labels for 5 poses"):
        P.unrealego_errors(pred, target, actions[:4])
    paths = P.write_protocol_report(r, tmp_path, "stereo model", "unrealego")
    assert json.loads(paths["json"].read_text())["per_action"]["golf"]["samples"] == 2
    md = paths["md"].read_text()
    assert "UnrealEgo protocol" in md and "| golf | 2 |" in md and "| Mean over actions | 5 |" in md
