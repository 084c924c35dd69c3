"""The one definition of the skeleton: joint names and order, bones, left/right flip, body halves,
and name-based maps from other datasets' joint sets.

Order follows the official xR-EgoPose 22-joint order (the released evaluator's) with the spine chain, hips
and shoulders dropped. J = 16 pose joints; K = 15 heatmap joints (no Head).
"""

from __future__ import annotations

from typing import Mapping, Sequence, Union

import numpy as np

JOINTS: tuple[str, ...] = (
    "Neck", "Head",
    "LeftArm", "LeftForeArm", "LeftHand",
    "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
)
HEATMAP_JOINTS: tuple[str, ...] = tuple(n for n in JOINTS if n != "Head")
NUM_JOINTS = len(JOINTS)  # 16
NUM_HEATMAP_JOINTS = len(HEATMAP_JOINTS)  # 15
ROOT = "Neck"

# Parent of every joint but the root. Arms and UpLegs hang from Neck (the dropped spine chain).
PARENT: dict[str, str] = {
    "Head": "Neck",
    "LeftArm": "Neck", "LeftForeArm": "LeftArm", "LeftHand": "LeftForeArm",
    "RightArm": "Neck", "RightForeArm": "RightArm", "RightHand": "RightForeArm",
    "LeftUpLeg": "Neck", "LeftLeg": "LeftUpLeg", "LeftFoot": "LeftLeg", "LeftToeBase": "LeftFoot",
    "RightUpLeg": "Neck", "RightLeg": "RightUpLeg", "RightFoot": "RightLeg", "RightToeBase": "RightFoot",
}

UPPER_BODY: tuple[str, ...] = tuple(n for n in JOINTS if "Leg" not in n and "Foot" not in n and "Toe" not in n)
LOWER_BODY: tuple[str, ...] = tuple(n for n in JOINTS if n not in UPPER_BODY)


def mirror_name(name: str) -> str:
    """Left <-> Right in a joint name; names without a side map to themselves."""
    if name.startswith("Left"):
        return "Right" + name[4:]
    if name.startswith("Right"):
        return "Left" + name[5:]
    return name


def indices(names: Sequence[str], order: Sequence[str] = JOINTS) -> np.ndarray:
    """Positions of `names` in `order`, as an int64 array."""
    return np.array([list(order).index(n) for n in names], dtype=np.int64)


def flip_permutation(order: Sequence[str] = JOINTS) -> np.ndarray:
    """perm such that flipped[i] = original[perm[i]] after a horizontal mirror."""
    return indices([mirror_name(n) for n in order], order)


def bones(order: Sequence[str] = JOINTS) -> np.ndarray:
    """(n_bones, 2) int64 array of (parent, child) indices for the joints of `order`."""
    pairs = [(order.index(PARENT[n]), i) for i, n in enumerate(order) if n in PARENT and PARENT[n] in order]
    return np.array(pairs, dtype=np.int64)


FLIP_PERM = flip_permutation(JOINTS)
HEATMAP_FLIP_PERM = flip_permutation(HEATMAP_JOINTS)
BONES = bones(JOINTS)  # (15, 2)
HEATMAP_BONES = bones(HEATMAP_JOINTS)  # (14, 2)
UPPER_IDX = indices(UPPER_BODY)
LOWER_IDX = indices(LOWER_BODY)
HEATMAP_TO_POSE = indices(HEATMAP_JOINTS)  # pose index of each heatmap joint
ROOT_IDX = JOINTS.index(ROOT)

# ---------------------------------------------------------------------------------------------
# Maps from other joint sets. A map is {our joint name: source joint name, or a pair of source names
# whose midpoint it is}. Our joints missing from a map are absent in that source.
JointSource = Union[str, tuple[str, str]]

# Raw xR-EgoPose / Mixamo rig (prefix "mixamorig:" stripped) and CMU BVH in Motionbuilder style use
# our names directly.
MIXAMO_MAP: dict[str, JointSource] = {n: n for n in JOINTS}
CMU_MOTIONBUILDER_MAP: dict[str, JointSource] = {n: n for n in JOINTS}
CMU_3DSMAX_MAP: dict[str, JointSource] = {
    "Neck": "lowerneck", "Head": "Head",
    "LeftArm": "LeftShoulder", "LeftForeArm": "LeftElbow", "LeftHand": "LeftWrist",
    "RightArm": "RightShoulder", "RightForeArm": "RightElbow", "RightHand": "RightWrist",
    "LeftUpLeg": "LeftHip", "LeftLeg": "LeftKnee", "LeftFoot": "LeftAnkle", "LeftToeBase": "LeftToe",
    "RightUpLeg": "RightHip", "RightLeg": "RightKnee", "RightFoot": "RightAnkle", "RightToeBase": "RightToe",
}

COCO_JOINTS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)
MPII_JOINTS: tuple[str, ...] = (
    "r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle", "pelvis", "thorax",
    "upper_neck", "head_top", "r_wrist", "r_elbow", "r_shoulder", "l_shoulder", "l_elbow", "l_wrist",
)
H36M_JOINTS: tuple[str, ...] = (
    "pelvis", "R_hip", "R_knee", "R_foot", "L_hip", "L_knee", "L_foot", "spine", "thorax",
    "neck_base", "head", "L_shoulder", "L_elbow", "L_wrist", "R_shoulder", "R_elbow", "R_wrist",
)


def _limb_map(shoulder: str, elbow: str, wrist: str, hip: str, knee: str, ankle: str, left: str, right: str):
    """Arm/ForeArm/Hand/UpLeg/Leg/Foot of both sides from a dataset's side-templated names."""
    out: dict[str, JointSource] = {}
    for side, tag in (("Left", left), ("Right", right)):
        for ours, theirs in (("Arm", shoulder), ("ForeArm", elbow), ("Hand", wrist),
                             ("UpLeg", hip), ("Leg", knee), ("Foot", ankle)):
            out[side + ours] = theirs.format(s=tag)
    return out


# Bandai-Namco Research motion datasets (UpperArm_L = shoulder joint, LowerArm_L = elbow, UpperLeg_L = hip).
BANDAI_MAP: dict[str, JointSource] = {
    "Neck": "Neck", "Head": "Head", "LeftToeBase": "Toes_L", "RightToeBase": "Toes_R",
    **_limb_map("UpperArm_{s}", "LowerArm_{s}", "Hand_{s}", "UpperLeg_{s}", "LowerLeg_{s}", "Foot_{s}", "L", "R"),
}

# COCO: Neck = midpoint of the shoulders; no toes; its head keypoints are face points, not our Head.
COCO_MAP: dict[str, JointSource] = {
    "Neck": ("left_shoulder", "right_shoulder"),
    **_limb_map("{s}_shoulder", "{s}_elbow", "{s}_wrist", "{s}_hip", "{s}_knee", "{s}_ankle", "left", "right"),
}
# MPII: Neck <- thorax (the base of the neck, like Mixamo's Neck); Head <- head_top is not the
# Mixamo head joint, so Head stays absent.
MPII_MAP: dict[str, JointSource] = {
    "Neck": "thorax",
    **_limb_map("{s}_shoulder", "{s}_elbow", "{s}_wrist", "{s}_hip", "{s}_knee", "{s}_ankle", "l", "r"),
}
# Human3.6M 17: Neck <- thorax, Head <- head; no toes.
H36M_MAP: dict[str, JointSource] = {
    "Neck": "thorax", "Head": "head",
    **_limb_map("{s}_shoulder", "{s}_elbow", "{s}_wrist", "{s}_hip", "{s}_knee", "{s}_foot", "L", "R"),
}

# Mo2Cap2 / EgoPW / SceneEgo 15 joints (egowholemocap keypoints_mapping/mo2cap2.py): no Head, no pelvis;
# index 1 is the wearer's right shoulder (image right). Parents index this order (the root is its own).
MO2CAP2_JOINTS: tuple[str, ...] = (
    "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow", "left_wrist",
    "right_hip", "right_knee", "right_ankle", "right_toe", "left_hip", "left_knee", "left_ankle", "left_toe",
)
MO2CAP2_PARENTS: tuple[int, ...] = (0, 0, 1, 2, 0, 4, 5, 1, 7, 8, 9, 4, 11, 12, 13)
MO2CAP2_UPPER: tuple[str, ...] = MO2CAP2_JOINTS[:7]   # the protocol's upper body: 0-6
MO2CAP2_LOWER: tuple[str, ...] = MO2CAP2_JOINTS[7:]   # lower body: 7-14
MO2CAP2_MAP: dict[str, JointSource] = {
    "Neck": "neck", "LeftToeBase": "left_toe", "RightToeBase": "right_toe",
    **_limb_map("{s}_shoulder", "{s}_elbow", "{s}_wrist", "{s}_hip", "{s}_knee", "{s}_ankle", "left", "right"),
}
# Our pose index of each Mo2Cap2 joint, by name: a 16-joint pose -> the 15 Mo2Cap2 joints.
OURS_OF_MO2CAP2 = indices([next(o for o, t in MO2CAP2_MAP.items() if t == n) for n in MO2CAP2_JOINTS])

# UnrealEgo / UnrealEgo2 16 evaluation joints (UnrealEgo utils/loss.py, the UE4 mannequin's names; UnrealEgo-RW names
# them as ours): the same 16 as ours by name (upperarm = shoulder, lowerarm = elbow, thigh = hip, calf = knee,
# ball = toe). Their poses are relative to the pelvis, which is none of the 16.
UNREALEGO_JOINTS: tuple[str, ...] = (
    "head", "neck_01", "upperarm_l", "upperarm_r", "lowerarm_l", "lowerarm_r", "hand_l", "hand_r",
    "thigh_l", "thigh_r", "calf_l", "calf_r", "foot_l", "foot_r", "ball_l", "ball_r",
)
UNREALEGO_ROOT = "pelvis"
UNREALEGO_MAP: dict[str, JointSource] = {
    "Neck": "neck_01", "Head": "head", "LeftToeBase": "ball_l", "RightToeBase": "ball_r",
    **_limb_map("upperarm_{s}", "lowerarm_{s}", "hand_{s}", "thigh_{s}", "calf_{s}", "foot_{s}", "l", "r"),
}


def map_joints(
    values: np.ndarray,
    source_names: Sequence[str],
    mapping: Mapping[str, JointSource],
    target: Sequence[str] = HEATMAP_JOINTS,
    present: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-order per-joint values of a source skeleton into `target` by name.

    values: (N_src, D) float; present: (N_src,) bool (default all True).
    Returns (len(target), D) float32 values (zeros where absent) and (len(target),) bool presence.
    A midpoint joint is present only when both of its parents are.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] != len(source_names):
        raise ValueError(f"expected {len(source_names)} source joints, got {values.shape[0]}")
    present = np.ones(len(source_names), bool) if present is None else np.asarray(present, bool)
    where = {n: i for i, n in enumerate(source_names)}
    out = np.zeros((len(target), values.shape[1]), np.float32)
    ok = np.zeros(len(target), bool)
    for t, name in enumerate(target):
        src = mapping.get(name)
        if src is None:
            continue
        parts = (src,) if isinstance(src, str) else src
        if not all(p in where for p in parts):
            continue
        idx = [where[p] for p in parts]
        if present[idx].all():
            out[t] = values[idx].mean(axis=0)
            ok[t] = True
    return out, ok


def map_keypoints(keypoints: np.ndarray, source_names: Sequence[str], mapping: Mapping[str, JointSource]) -> np.ndarray:
    """(N_src, 3) [x, y, v] keypoints (v: 0 unlabelled, 1 occluded, 2 visible) -> (15, 3) heatmap joints.

    A midpoint joint takes the mean position and the lower visibility of its two parents, and is
    labelled only when both are.
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    labelled = keypoints[:, 2] > 0
    xy, ok = map_joints(keypoints[:, :2], source_names, mapping, HEATMAP_JOINTS, labelled)
    out = np.zeros((NUM_HEATMAP_JOINTS, 3), np.float32)
    where = {n: i for i, n in enumerate(source_names)}
    for t, name in enumerate(HEATMAP_JOINTS):
        if ok[t]:
            src = mapping[name]
            parts = (src,) if isinstance(src, str) else src
            out[t, :2] = xy[t]
            out[t, 2] = min(keypoints[where[p], 2] for p in parts)
    return out
