"""Other datasets' evaluation protocols on our 16-joint poses, joints taken by name.

Mo2Cap2 (Xu et al. 2019; the authors' Python ports: egowholemocap pose3d_eval, SceneEgo
utils/calculate_errors.py): the 15 Mo2Cap2 joints (skeleton.MO2CAP2_JOINTS, no Head), errors in mm on all of
them, each frame aligned on its own:
- MPJPE: no alignment (both poses as given, Neck-relative in this framework);
- PA-MPJPE: Procrustes of the prediction onto the ground truth, no reflection; with scale (the authors'
  default, `align_skeleton(scale=True)`) or rigid only (`scale=False`: rotation and translation);
- BA-MPJPE: both poses' bones first set to reference lengths along the parent chain (the root kept, each
  bone's direction kept), then the same Procrustes.
Reported overall, upper body (joints 0-6), lower body (7-14) and per action (the dataset's own labels).

SceneEgo (Wang et al. 2023, utils/calculate_errors.py): the same 15 joints and the same three metrics (MPJPE
without alignment, PA-MPJPE, BA-MPJPE), reported per sequence (SceneEgo has no action labels).

Human3.6M in the literature's protocols (Martinez et al. 2017, VideoPose3D): the dataset's 17 joints
(skeleton.H36M_JOINTS) in mm, both poses moved onto their own pelvis; protocol 1 = MPJPE, protocol 2 = PA-MPJPE
(similarity Procrustes per frame), per action and as the mean over actions. A model on our 16 joints predicts 15
of the 17 by name (spine and neck_base it has not: left out of both averages, `joints` in the result says which
were scored), its pelvis being the midpoint of its hips (the H36M pelvis is that midpoint: the hips are opposite
offsets of it).

UnrealEgo / UnrealEgo2 (Akada et al. 2022, 2024; UnrealEgo utils/util.py compute_similarity_transform): the 16
evaluation joints, which are ours by name (skeleton.UNREALEGO_MAP), both poses relative to the pelvis (none of the
16: the samples keep it as pelvis3d.npy, the authors' models predict pelvis-relative poses), mm: MPJPE without
alignment and PA-MPJPE (similarity Procrustes per frame, no reflection), over all frames, per motion category (the
samples' `action`) and as the mean over the categories.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..skeleton import (
    H36M_JOINTS,
    H36M_MAP,
    JOINTS,
    MO2CAP2_JOINTS,
    MO2CAP2_LOWER,
    MO2CAP2_PARENTS,
    MO2CAP2_UPPER,
    OURS_OF_MO2CAP2,
    indices,
)
from .metrics import joint_errors, procrustes_align

# protocol -> the Sample json field its per-group rows are keyed by, and its report's description
PROTOCOL_GROUPS: dict[str, str] = {"mo2cap2": "action", "sceneego": "sequence", "h36m": "action",
                                   "unrealego": "action"}
PROTOCOL_TEXT = {"mo2cap2": "Mo2Cap2 protocol, 15 joints, mm (upper: joints 0-6, lower: 7-14).",
                 "sceneego": "SceneEgo protocol, the 15 Mo2Cap2 joints, mm (upper: joints 0-6, lower: 7-14).",
                 "h36m": "Human3.6M protocols, pelvis-relative, mm: MPJPE = protocol 1, PA-MPJPE = protocol 2.",
                 "unrealego": "UnrealEgo protocol, 16 joints, pelvis-relative, mm, per motion category (a model on our "
                              "16 joints: its pelvis the midpoint of its hips)."}


def to_mo2cap2(poses: np.ndarray) -> np.ndarray:
    """(N, 16, 3) poses in our joint order -> (N, 15, 3) in the Mo2Cap2 order, by name."""
    return np.asarray(poses)[:, OURS_OF_MO2CAP2]


def reference_bone_lengths(reference) -> np.ndarray:
    """A reference Mo2Cap2 pose (15, 3) (e.g. the authors' mean3D) or its 14 bone lengths -> (15,) lengths of
    the bone ending at each joint (0 at the root), in the reference's unit."""
    ref = np.asarray(reference, np.float64)
    if ref.shape == (15, 3):
        return np.linalg.norm(ref - ref[list(MO2CAP2_PARENTS)], axis=-1)
    if ref.shape == (14,):
        return np.concatenate([[0.0], ref])
    raise ValueError(f"reference bone lengths must be a (15, 3) Mo2Cap2 pose or 14 lengths, got shape {ref.shape}")


def rescale_bones(poses: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(N, 15, 3) Mo2Cap2 poses with every bone set to `lengths` (15,) along the parent chain: the root
    stays, each child = its (already moved) parent + the bone's direction x its reference length."""
    poses = np.asarray(poses, np.float64)
    out = poses.copy()
    for j, p in enumerate(MO2CAP2_PARENTS):  # parents precede their children
        if j == p:
            continue
        bone = poses[:, j] - poses[:, p]
        out[:, j] = out[:, p] + bone / np.maximum(np.linalg.norm(bone, axis=-1, keepdims=True), 1e-12) * lengths[j]
    return out


def mo2cap2_errors(pred: np.ndarray, target: np.ndarray, actions: Sequence[str | None] | None = None,
                   bone_lengths=None, scale: bool = True, group: str = "action") -> dict:
    """The Mo2Cap2 (and SceneEgo) protocol on (N, 15, 3) Mo2Cap2-order poses in metres -> errors in mm.

    actions: (N,) labels of the `group` field (None: no label; counted in the totals only). bone_lengths:
    anything `reference_bone_lengths` takes (metres); BA-MPJPE is left out without it. Returns {"samples",
    "mpjpe_mm", "pa_mpjpe_mm", ["ba_mpjpe_mm"], each also as "<metric>_upper" / "<metric>_lower", and
    "per_<group>": {label: {the same keys}}}.
    """
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.shape[1:] != (len(MO2CAP2_JOINTS), 3):
        raise ValueError(f"pred {pred.shape} and target {target.shape} must both be (N, 15, 3)")
    errors = {"mpjpe_mm": joint_errors(pred, target),
              "pa_mpjpe_mm": joint_errors(procrustes_align(pred, target, scale=scale), target)}
    if bone_lengths is not None:
        lengths = reference_bone_lengths(bone_lengths)
        p, t = rescale_bones(pred, lengths), rescale_bones(target, lengths)
        errors["ba_mpjpe_mm"] = joint_errors(procrustes_align(p, t, scale=scale), t)
    up, lo = indices(MO2CAP2_UPPER, MO2CAP2_JOINTS), indices(MO2CAP2_LOWER, MO2CAP2_JOINTS)

    def summary(rows: np.ndarray) -> dict:
        out: dict = {"samples": int(rows.sum())}
        for name, e in errors.items():
            e = e[rows] * 1000.0
            out[name] = float(e.mean()) if len(e) else float("nan")
            base = name.removesuffix("_mm")
            out[f"{base}_upper_mm"] = float(e[:, up].mean()) if len(e) else float("nan")
            out[f"{base}_lower_mm"] = float(e[:, lo].mean()) if len(e) else float("nan")
        return out

    result = summary(np.ones(len(pred), bool))
    labels = np.array([a if a is not None else "" for a in actions] if actions is not None else [""] * len(pred))
    if len(labels) != len(pred):
        raise ValueError(f"{len(labels)} action labels for {len(pred)} poses")
    result[f"per_{group}"] = {a: summary(labels == a) for a in sorted(set(labels.tolist()) - {""})}
    return result


def write_protocol_report(result: dict, out_dir, title: str, protocol: str = "mo2cap2") -> dict[str, Path]:
    """`mo2cap2_errors` (or `h36m_errors`) output of `protocol` (PROTOCOL_GROUPS) -> <protocol>.json and
    <protocol>.md (one row per action / sequence, then All, and the mean over actions where given) in `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    group = PROTOCOL_GROUPS[protocol]
    paths = {"json": out_dir / f"{protocol}.json", "md": out_dir / f"{protocol}.md"}
    paths["json"].write_text(json.dumps({"title": title, **result}, indent=2) + "\n")
    cols = [f"{m}{part}" for m in ("mpjpe", "pa_mpjpe", "ba_mpjpe") for part in ("", "_upper", "_lower")
            if f"{m}{part}_mm" in result]
    lines = [f"# {title}", "", PROTOCOL_TEXT[protocol], "",
             f"| {group} | samples | " + " | ".join(c.replace("_", " ") for c in cols) + " |",
             "|---" * (len(cols) + 2) + "|"]
    rows = [*result[f"per_{group}"].items(), ("All", result)]
    if "mean_over_actions" in result:
        rows.append(("Mean over actions", {"samples": result["samples"], **result["mean_over_actions"]}))
    for name, row in rows:
        lines.append(f"| {name} | {row['samples']} | " + " | ".join(f"{row[c + '_mm']:.1f}" for c in cols) + " |")
    paths["md"].write_text("\n".join(lines) + "\n")
    return paths

H36M_PELVIS = H36M_JOINTS.index("pelvis")


def to_h36m(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 16, 3) poses in our joint order -> (N, 17, 3) in the Human3.6M order (by name through H36M_MAP, the
    pelvis the midpoint of the hips; zeros where we have no joint) and the (17,) bool joints filled."""
    poses = np.asarray(poses, np.float64)
    out = np.zeros((len(poses), len(H36M_JOINTS), 3))
    known = np.zeros(len(H36M_JOINTS), bool)
    for ours, theirs in H36M_MAP.items():
        out[:, H36M_JOINTS.index(theirs)] = poses[:, JOINTS.index(ours)]
        known[H36M_JOINTS.index(theirs)] = True
    out[:, H36M_PELVIS] = poses[:, indices(["LeftUpLeg", "RightUpLeg"])].mean(1)
    known[H36M_PELVIS] = True
    return out, known


def h36m_errors(pred: np.ndarray, target: np.ndarray, actions: Sequence[str], joints=None) -> dict:
    """Protocols 1 and 2 on (N, 17, 3) Human3.6M-order poses in metres -> mm.

    Both poses are moved onto their own pelvis; `joints` (17,) bool: the joints scored (default all). Returns
    {"samples", "joints" (names scored), "mpjpe_mm" (protocol 1), "pa_mpjpe_mm" (protocol 2), both over all
    frames, "mean_over_actions": {the two metrics averaged over the actions' means, as the literature's tables},
    "per_action": {action: {"samples", "mpjpe_mm", "pa_mpjpe_mm"}}}.
    """
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.shape[1:] != (len(H36M_JOINTS), 3):
        raise ValueError(f"pred {pred.shape} and target {target.shape} must both be (N, 17, 3)")
    scored = np.ones(len(H36M_JOINTS), bool) if joints is None else np.asarray(joints, bool)
    p = (pred - pred[:, H36M_PELVIS:H36M_PELVIS + 1])[:, scored]
    t = (target - target[:, H36M_PELVIS:H36M_PELVIS + 1])[:, scored]
    return {"samples": len(pred), "joints": [n for n, s in zip(H36M_JOINTS, scored) if s],
            **_mpjpe_pa_per_action(p, t, actions)}


def unrealego_errors(pred: np.ndarray, target: np.ndarray, actions: Sequence[str]) -> dict:
    """The UnrealEgo protocol on (N, 16, 3) pelvis-relative poses in our joint order (the 16 UnrealEgo joints by
    name), metres -> mm: the result of h36m_errors' layout without "joints" ({"samples", "mpjpe_mm",
    "pa_mpjpe_mm", "mean_over_actions", "per_action"}), actions being the motion categories."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape != target.shape or pred.shape[1:] != (len(JOINTS), 3):
        raise ValueError(f"pred {pred.shape} and target {target.shape} must both be (N, 16, 3)")
    return {"samples": len(pred), **_mpjpe_pa_per_action(pred, target, actions)}


def _mpjpe_pa_per_action(pred: np.ndarray, target: np.ndarray, actions: Sequence[str]) -> dict:
    """(N, J, 3) poses, aligned as the protocol wants, metres -> {"mpjpe_mm", "pa_mpjpe_mm" (similarity Procrustes
    per frame), "mean_over_actions", "per_action"} in mm, each frame's error the mean over its J joints."""
    if len(actions) != len(pred):
        raise ValueError(f"{len(actions)} action labels for {len(pred)} poses")
    errors = {"mpjpe_mm": joint_errors(pred, target).mean(1) * 1000.0,
              "pa_mpjpe_mm": joint_errors(procrustes_align(pred, target, scale=True), target).mean(1) * 1000.0}
    labels = np.asarray(actions, dtype=object)
    per_action = {}
    for a in sorted(set(labels.tolist())):
        rows = labels == a
        per_action[a] = {"samples": int(rows.sum()), **{k: float(e[rows].mean()) for k, e in errors.items()}}
    return {**{k: float(e.mean()) for k, e in errors.items()},
            "mean_over_actions": {k: float(np.mean([r[k] for r in per_action.values()])) for k in errors},
            "per_action": per_action}
