"""Motion import: BVH (CMU Motionbuilder or 3dsmax joint names) and a documented NPZ format.

NPZ format (np.savez, no pickled objects):
  joints    float (T, 16, 3)  world metres, Y up, skeleton.JOINTS order (Neck first)
  fps       float scalar      frames per second
  action    str scalar        optional clip name (actions.CLIP_CATEGORY gives its category)
  head_rot  float (T, 3, 3)   optional head frames: rotation head -> world whose columns are the head's
                              left, up and forward axes in world coordinates; without it the head
                              orientation follows from the joints (body.head_frame_from_joints; the
                              recipe then pitches it down by a per-subject 10-30 degrees)
Everything is resampled to 30 fps (linear in positions; head frames re-orthonormalised).
Bad files raise MotionError naming the file and the reason.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...skeleton import CMU_3DSMAX_MAP, CMU_MOTIONBUILDER_MAP, JOINTS, NUM_JOINTS, map_joints
from .body import Motion, rot_x, rot_y, rot_z

CMU_UNIT_M = 0.0254 / 0.45  # 1 CMU unit = 1/0.45 inch = 0.05644 m
TARGET_FPS = 30.0


class MotionError(InputError):
    """A motion file that cannot be used; the message names the file."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: {reason}")


# -- BVH ----------------------------------------------------------------------------------------------
def _parse_bvh(text: str, path) -> tuple[list, np.ndarray, float]:
    """-> joints [(name, parent index, offset (3,), channels [str])], motion (F, C) floats, frame time."""
    tokens = re.findall(r"[^\s{}]+|[{}]", text)
    joints: list = []
    stack: list[int] = []  # joint index per open bracket (-1 for an End Site)
    i = 0
    pending: str | None = None
    current: int = -1  # joint whose OFFSET / CHANNELS come next (-1: an End Site)
    try:
        if tokens[0] != "HIERARCHY":
            raise MotionError(path, "not a BVH file (no HIERARCHY)")
        i = 1
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                pending = tokens[i + 1]
                i += 2
            elif tok == "End":
                pending = None
                i += 2  # "End Site"
            elif tok == "{":
                if pending is None:
                    current = -1
                else:
                    parents = [k for k in stack if k >= 0]
                    joints.append([pending, parents[-1] if parents else -1, np.zeros(3), []])
                    current = len(joints) - 1
                stack.append(current)
                pending = None
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                if current >= 0:
                    joints[current][2] = np.array([float(v) for v in tokens[i + 1:i + 4]])
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                if current < 0:
                    raise MotionError(path, "CHANNELS inside an End Site")
                joints[current][3] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                raise MotionError(path, f"unexpected token {tok!r} in HIERARCHY")
        if tokens[i + 1] != "Frames:" or tokens[i + 3:i + 5] != ["Frame", "Time:"]:
            raise MotionError(path, "MOTION section lacks 'Frames:' / 'Frame Time:'")
        n_frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
        values = np.array(tokens[i + 6:], dtype=np.float64)
    except (IndexError, ValueError) as e:
        if isinstance(e, MotionError):
            raise
        raise MotionError(path, f"malformed BVH: {e}") from None
    n_ch = sum(len(j[3]) for j in joints)
    if n_frames < 1 or values.size != n_frames * n_ch:
        raise MotionError(path, f"MOTION has {values.size} values, expected {n_frames} frames x {n_ch} channels")
    if not np.isfinite(values).all():
        raise MotionError(path, "MOTION has non-finite values")
    if frame_time <= 0:
        raise MotionError(path, f"bad Frame Time {frame_time}")
    return joints, values.reshape(n_frames, n_ch), frame_time


def _bvh_world_positions(joints: list, motion: np.ndarray) -> np.ndarray:
    """Forward kinematics: (F, n_joints, 3) world positions in file units."""
    F = motion.shape[0]
    n = len(joints)
    pos = np.zeros((F, n, 3))
    rot = np.zeros((F, n, 3, 3))
    col = 0
    axis_rot = {"X": rot_x, "Y": rot_y, "Z": rot_z}
    for k, (_name, parent, offset, channels) in enumerate(joints):
        local_t = np.broadcast_to(offset, (F, 3)).copy()
        local_r = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        for ch in channels:
            v = motion[:, col]
            col += 1
            axis, kind = ch[0].upper(), ch[1:].lower()
            if kind == "position":
                local_t[:, "XYZ".index(axis)] += v
            elif kind == "rotation":
                local_r = local_r @ axis_rot[axis](np.radians(v))
            else:
                raise ValueError(f"unknown BVH channel {ch!r}")
        if parent < 0:
            pos[:, k], rot[:, k] = local_t, local_r
        else:
            pos[:, k] = pos[:, parent] + np.einsum("fij,fj->fi", rot[:, parent], local_t)
            rot[:, k] = rot[:, parent] @ local_r
    return pos


def load_bvh(path, unit_scale: float = CMU_UNIT_M, action: str | None = None) -> Motion:
    """A BVH file with CMU Motionbuilder (Neck, LeftArm, ...) or 3dsmax (lowerneck, LeftShoulder, ...)
    joint names -> Motion at 30 fps, metres (offsets times unit_scale), Y up."""
    path = Path(path)
    joints, motion, frame_time = _parse_bvh(path.read_text(errors="replace"), path)
    names = [j[0] for j in joints]
    if len(set(names)) != len(names):
        raise MotionError(path, "duplicate joint names")
    pos = _bvh_world_positions(joints, motion) * unit_scale
    mapping = None
    for candidate in (CMU_MOTIONBUILDER_MAP, CMU_3DSMAX_MAP):
        if all(src in names for src in candidate.values()):
            mapping = candidate
            break
    if mapping is None:
        missing = {label: sorted(set(m.values()) - set(names)) for label, m in
                   (("motionbuilder", CMU_MOTIONBUILDER_MAP), ("3dsmax", CMU_3DSMAX_MAP))}
        raise MotionError(path, f"joint names match no known BVH naming; missing {missing}")
    F = pos.shape[0]
    flat = pos.transpose(1, 0, 2).reshape(len(names), F * 3)  # map all frames in one call
    out = map_joints(flat, names, mapping, JOINTS)[0].astype(np.float64).reshape(NUM_JOINTS, F, 3).transpose(1, 0, 2)
    return check_motion(resample(Motion(out, 1.0 / frame_time, action, None, path.stem), TARGET_FPS), path)


# -- NPZ ----------------------------------------------------------------------------------------------
def load_npz(path) -> Motion:
    """The NPZ format of the module docstring -> Motion at 30 fps."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise MotionError(path, f"cannot read NPZ: {e}") from None
    unknown = set(data) - {"joints", "fps", "action", "head_rot"}
    if unknown:
        raise MotionError(path, f"unknown keys {sorted(unknown)} (allowed: joints, fps, action, head_rot)")
    for key in ("joints", "fps"):
        if key not in data:
            raise MotionError(path, f"missing {key!r}")
    joints = data["joints"]
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or joints.shape[0] < 1:
        raise MotionError(path, f"'joints' must be (T, {NUM_JOINTS}, 3) in order {JOINTS}, got {joints.shape}")
    if not np.issubdtype(joints.dtype, np.number):
        raise MotionError(path, f"'joints' must be numeric, got {joints.dtype}")
    fps = data["fps"]
    if fps.size != 1 or not np.issubdtype(fps.dtype, np.number) or not np.isfinite(fps).all() or float(fps) <= 0:
        raise MotionError(path, f"'fps' must be one positive number, got {fps!r}")
    action = None
    if "action" in data:
        if data["action"].dtype.kind != "U" or data["action"].size != 1:
            raise MotionError(path, "'action' must be one string")
        action = str(data["action"].reshape(()))
    head = None
    if "head_rot" in data:
        head = data["head_rot"].astype(np.float64)
        if head.shape != (joints.shape[0], 3, 3):
            raise MotionError(path, f"'head_rot' must be (T, 3, 3) with T = {joints.shape[0]}, got {head.shape}")
        if not np.isfinite(head).all():
            raise MotionError(path, "'head_rot' has non-finite values")
        err = np.abs(head.transpose(0, 2, 1) @ head - np.eye(3)).max()
        if err > 1e-3 or (np.linalg.det(head) < 0).any():
            raise MotionError(path, f"'head_rot' must hold rotations (orthonormal, det +1); max error {err:.3g}")
    motion = Motion(joints.astype(np.float64), float(fps), action, head, path.stem)
    return check_motion(resample(check_motion(motion, path), TARGET_FPS), path)


def load_motion(path) -> Motion:
    """BVH or NPZ by extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".bvh":
        return load_bvh(path)
    if suffix == ".npz":
        return load_npz(path)
    raise MotionError(path, "unknown motion format (use .bvh or .npz)")


# -- shared ------------------------------------------------------------------------------------------
def check_motion(motion: Motion, path) -> Motion:
    """Finite joints, no zero-length Neck->Head, bone lengths below 1 m (a unit mistake otherwise)."""
    j = motion.joints
    if not np.isfinite(j).all():
        bad = np.argwhere(~np.isfinite(j).all(-1))[0]
        raise MotionError(path, f"non-finite joint values (first at frame {bad[0]}, joint {JOINTS[bad[1]]})")
    from .body import bone_lengths

    for child, length in bone_lengths(j).items():
        if child == "Head" and (length < 1e-4).any():
            raise MotionError(path, "Neck and Head coincide: cannot derive the head orientation")
        if (length > 1.0).any():
            raise MotionError(path, f"bone to {child} is {length.max():.2f} m long: wrong units?")
    return motion


def resample(motion: Motion, fps: float = TARGET_FPS) -> Motion:
    """Linear resampling of positions (and head frames, re-orthonormalised) to `fps`."""
    T = motion.joints.shape[0]
    if abs(motion.fps - fps) < 1e-6 or T == 1:
        return Motion(motion.joints, fps if T == 1 else motion.fps, motion.action, motion.head_rot, motion.name)
    duration = (T - 1) / motion.fps
    t_new = np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps
    src = t_new * motion.fps
    i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (src - i0)[:, None, None]
    joints = (1 - w) * motion.joints[i0] + w * motion.joints[i1]
    head = None
    if motion.head_rot is not None:
        h = (1 - w) * motion.head_rot[i0] + w * motion.head_rot[i1]
        u, _, vt = np.linalg.svd(h)
        head = u @ vt
    return Motion(joints, fps, motion.action, head, motion.name)
