"""Motion import: BVH (CMU Motionbuilder / 3dsmax, Mixamo, Bandai-Namco joint names, or a JSON joint map)
and a documented NPZ format.

BVH: positions come from forward kinematics alone (offsets, channel order, Euler angles in degrees), so the
rig's local bone axes do not matter. A joint's position channels replace its OFFSET on that axis. Units are
given (UNITS) or detected from the skeleton's height (a warning is printed). Joint names are matched against
BVH_NAMINGS, after stripping a `mixamorig:` prefix; `joint_map` (a JSON file {our joint: source joint, or a
[a, b] pair whose midpoint it is}, every skeleton.JOINTS key) names the joints of any other rig.

NPZ format (np.savez, no pickled objects):
  joints    float (T, 16, 3)  world metres, Y up, skeleton.JOINTS order (Neck first)
  fps       float scalar      frames per second
  action    str scalar        optional clip name (actions.action_category gives its category)
  head_rot  float (T, 3, 3)   optional head frames: rotation head -> world whose columns are the head's
                              left, up and forward axes in world coordinates; without it the head
                              orientation follows from the joints (body.head_frame_from_joints; the
                              recipe then pitches it down by a per-subject 10-30 degrees)
Everything is resampled to 30 fps (linear in positions; head frames re-orthonormalised) and checked
(check_motion). Bad files raise MotionError naming the file and the reason.
"""

from __future__ import annotations

import functools
import json
import re
import sys
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...skeleton import (
    BANDAI_MAP,
    CMU_3DSMAX_MAP,
    CMU_MOTIONBUILDER_MAP,
    JOINTS,
    MIXAMO_MAP,
    NUM_JOINTS,
    JointSource,
    map_joints,
)
from .body import ADULT_BONE_RANGE, Motion, bone_lengths, rot_x, rot_y, rot_z

CMU_UNIT_M = 0.0254 / 0.45  # 1 CMU unit = 1/0.45 inch = 0.05644 m
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": CMU_UNIT_M}  # metres per unit
TARGET_FPS = 30.0
BVH_NAMINGS: dict[str, dict[str, JointSource]] = {
    "motionbuilder": CMU_MOTIONBUILDER_MAP, "3dsmax": CMU_3DSMAX_MAP, "mixamo": MIXAMO_MAP, "bandai": BANDAI_MAP,
}
_MIXAMO_PREFIX = re.compile(r"^mixamorig\d*:")
_CHANNELS = {a + k for a in "XYZ" for k in ("position", "rotation")}
# Stature proxy: the chain Head -> Neck -> hip -> knee -> ankle (rotation-invariant), plausible adult range.
STATURE_BONES = ("Head", "LeftUpLeg", "LeftLeg", "LeftFoot")
STATURE_RANGE_M = tuple(f * sum(ADULT_BONE_RANGE[b.replace("Left", "")][i] for b in STATURE_BONES)
                        for f, i in ((0.85, 0), (1.15, 1)))
RIGID_BONES = ("LeftForeArm", "LeftHand", "RightForeArm", "RightHand", "LeftLeg", "LeftFoot", "RightLeg",
               "RightFoot")  # bones between two real joints of every rig (no dropped spine / clavicle between)
RIGID_TOLERANCE = 0.05  # relative spread (max - min) / median allowed over a clip
FOOT_JOINTS = [JOINTS.index(n) for n in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")]
FOOT_CLEARANCE_M = 0.03  # placement puts the 5th percentile of the lowest foot joint this high
NEAR_FLOOR_M = 0.25  # after placement, the lowest foot joint is this close to the floor ...
NEAR_FLOOR_FRACTION = 0.5  # ... in at least this fraction of the frames


class MotionError(InputError):
    """A motion file that cannot be used; the message names the file."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: {reason}")


# -- BVH ----------------------------------------------------------------------------------------------
def _parse_bvh(text: str, path) -> tuple[list, np.ndarray, float]:
    """-> joints [(name, parent index, offset (3,), channels [str])], motion (F, C) floats, frame time (s)."""
    tokens = re.findall(r"[^\s{}]+|[{}]", text)
    try:
        if tokens[0] != "HIERARCHY":
            raise MotionError(path, "not a BVH file (no HIERARCHY)")
        joints, i = _parse_hierarchy(tokens, path)
        if tokens[i + 1] != "Frames:" or tokens[i + 3:i + 5] != ["Frame", "Time:"]:
            raise MotionError(path, "MOTION section lacks 'Frames:' / 'Frame Time:'")
        n_frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
    except (IndexError, ValueError) as e:
        raise MotionError(path, f"malformed BVH: {e}") from None
    motion = _parse_motion(tokens[i + 6:], joints, n_frames, path)
    if frame_time <= 0:
        raise MotionError(path, f"bad Frame Time {frame_time}")
    return joints, motion, frame_time


def _parse_hierarchy(tokens: list[str], path) -> tuple[list, int]:
    """The HIERARCHY section from tokens[1] on -> (joints [(name, parent index, offset (3,), channels [str])],
    index of the "MOTION" token). IndexError / ValueError where the tokens run out or a number is malformed."""
    joints: list = []
    stack: list[int] = []  # joint index per open bracket (-1 for an End Site)
    pending: str | None = None
    current: int = -1  # joint whose OFFSET / CHANNELS come next (-1: an End Site)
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
            i = _parse_channels(tokens, i, joints, current, path)
        else:
            raise MotionError(path, f"unexpected token {tok!r} in HIERARCHY")
    return joints, i


def _parse_channels(tokens: list[str], i: int, joints: list, current: int, path) -> int:
    """The CHANNELS statement at tokens[i] -> joint `current`'s channel names; returns the index after it."""
    n = int(tokens[i + 1])
    if current < 0:
        raise MotionError(path, "CHANNELS inside an End Site")
    channels = tokens[i + 2:i + 2 + n]
    bad = [c for c in channels if c[:1].upper() + c[1:].lower() not in _CHANNELS]
    if bad:
        raise MotionError(path, f"joint {joints[current][0]}: unknown channel {bad[0]!r}")
    joints[current][3] = channels
    return i + 2 + n


def _parse_motion(raw: list[str], joints: list, n_frames: int, path) -> np.ndarray:
    """The MOTION values (the tokens after "Frame Time: t") -> (n_frames, channels) float64, checked: the count,
    numbers, finite."""
    n_ch = sum(len(j[3]) for j in joints)
    if n_frames < 1 or len(raw) != n_frames * n_ch:
        raise MotionError(path, f"truncated or overlong MOTION: {len(raw)} values, expected {n_frames} frames x "
                                f"{n_ch} channels")
    try:
        values = np.array(raw, dtype=np.float64)
    except ValueError:
        k = next(k for k, v in enumerate(raw) if not _is_float(v))
        names = [f"{j[0]} {c}" for j in joints for c in j[3]]
        raise MotionError(path, f"non-numeric value {raw[k]!r} at frame {k // n_ch}, channel "
                                f"{names[k % n_ch]}") from None
    if not np.isfinite(values).all():
        raise MotionError(path, "MOTION has non-finite values")
    return values.reshape(n_frames, n_ch)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _bvh_world_positions(joints: list, motion: np.ndarray) -> np.ndarray:
    """Forward kinematics: (F, n_joints, 3) world positions in file units. Position channels replace the
    OFFSET on their axis; rotation channels compose in their listed order (intrinsic)."""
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
                local_t[:, "XYZ".index(axis)] = v
            else:
                local_r = local_r @ axis_rot[axis](np.radians(v))
        if parent < 0:
            pos[:, k], rot[:, k] = local_t, local_r
        else:
            pos[:, k] = pos[:, parent] + np.einsum("fij,fj->fi", rot[:, parent], local_t)
            rot[:, k] = rot[:, parent] @ local_r
    return pos


@functools.lru_cache(maxsize=8)
def load_joint_map(path: str) -> dict[str, JointSource]:
    """A JSON joint map {our joint: source joint name, or [a, b] (their midpoint)} covering skeleton.JOINTS."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read the joint map: {e}") from None
    if not isinstance(raw, dict):
        raise InputError(f"{path}: a joint map is a JSON object {{our joint: source joint}}")
    unknown = sorted(set(raw) - set(JOINTS))
    missing = [n for n in JOINTS if n not in raw]
    if unknown or missing:
        raise InputError(f"{path}: joint map keys must be {list(JOINTS)}; unknown {unknown}, missing {missing}")
    out: dict[str, JointSource] = {}
    for ours, src in raw.items():
        if isinstance(src, str):
            out[ours] = src
        elif isinstance(src, list) and len(src) == 2 and all(isinstance(x, str) for x in src):
            out[ours] = (src[0], src[1])
        else:
            raise InputError(f"{path}: joint map key {ours!r}: a source joint name or a [a, b] pair, got {src!r}")
    return out


def _sources(mapping: dict[str, JointSource]) -> set[str]:
    return {p for src in mapping.values() for p in ((src,) if isinstance(src, str) else src)}


def _match_naming(names: list[str], path, joint_map: str | None) -> dict[str, JointSource]:
    """The joint map (a BVH_NAMINGS entry, or the `joint_map` file's) that covers a BVH's joint names
    (mixamorig: prefix already stripped)."""
    candidates = {"joint map": load_joint_map(joint_map)} if joint_map else BVH_NAMINGS
    missing = {label: sorted(_sources(m) - set(names)) for label, m in candidates.items()}
    for label, lacking in missing.items():
        if not lacking:
            return candidates[label]
    if joint_map:
        raise MotionError(path, f"joints of {joint_map} not in the file: {missing['joint map']}")
    closest = min(missing, key=lambda k: len(missing[k]))
    raise MotionError(path, f"joint names match no known BVH naming ({', '.join(BVH_NAMINGS)}; closest: {closest}, "
                            f"missing {missing[closest]}); missing {missing}; pass a --joint-map JSON")


def stature(joints: np.ndarray) -> float:
    """(T, 16, 3) joints -> median length (joint units) of the chain Head -> Neck -> hip -> knee -> ankle."""
    lengths = bone_lengths(joints)
    return float(np.median(sum(lengths[b] for b in STATURE_BONES)))


def detect_units(joints: np.ndarray, path) -> str:
    """The UNITS key that makes the skeleton's stature proxy closest to the middle of STATURE_RANGE_M;
    prints a warning naming the file, the choice and the resulting height."""
    size = stature(joints)
    middle = float(np.sqrt(STATURE_RANGE_M[0] * STATURE_RANGE_M[1]))
    unit = min(UNITS, key=lambda u: abs(np.log(size * UNITS[u] / middle)))
    _warn_units(str(Path(path).parent), unit, f"{path}: head to ankle {size:.3g} file units = "
                                              f"{size * UNITS[unit]:.2f} m")
    return unit


_UNITS_WARNED: set[tuple[str, str]] = set()


def _warn_units(folder: str, unit: str, example: str) -> None:
    """The unit-detection warning, printed once per folder and unit (a corpus has hundreds of files)."""
    if (folder, unit) not in _UNITS_WARNED:
        _UNITS_WARNED.add((folder, unit))
        print(f"warning: no units given; detected {unit!r} from the skeleton for the BVH files in {folder} "
              f"(e.g. {example}); pass units to set them", file=sys.stderr)


def bvh_clip_info(path) -> tuple[str | None, str]:
    """(action, group) from a corpus file name: the Bandai-Namco `dataset-1_{content}_{style}_{id}` gives the
    content as action; CMU `{subject}_{trial}` groups a subject's trials; anything else is its own group."""
    stem = Path(path).stem
    bandai = re.fullmatch(r"dataset-\d+_([a-z-]+)_([a-z-]+)_(\d+)", stem)
    if bandai:
        return bandai.group(1), stem
    cmu = re.fullmatch(r"(\d+)_(\d+)", stem)
    if cmu:
        return None, f"cmu_subject_{int(cmu.group(1)):02d}"
    return None, stem


def load_bvh(path, units: str | None = None, joint_map: str | None = None, action: str | None = None) -> Motion:
    """A BVH file -> Motion at 30 fps, metres, Y up. units: a UNITS key, or None to detect them; joint_map:
    a JSON joint-map file for rigs outside BVH_NAMINGS; action: the clip's action (default: bvh_clip_info)."""
    path = Path(path)
    joints, motion, frame_time = _parse_bvh(path.read_text(errors="replace"), path)
    names = [_MIXAMO_PREFIX.sub("", j[0]) for j in joints]
    if len(set(names)) != len(names):
        raise MotionError(path, "duplicate joint names")
    mapping = _match_naming(names, path, joint_map)
    if units is not None and units not in UNITS:
        raise InputError(f"unknown units {units!r} (choose from {sorted(UNITS)})")
    pos = _bvh_world_positions(joints, motion)
    F = pos.shape[0]
    flat = pos.transpose(1, 0, 2).reshape(len(names), F * 3)  # map all frames in one call
    out = map_joints(flat, names, mapping, JOINTS)[0].astype(np.float64).reshape(NUM_JOINTS, F, 3).transpose(1, 0, 2)
    out *= UNITS[units or detect_units(out, path)]
    action = action if action is not None else bvh_clip_info(path)[0]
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


def load_motion(path, units: str | None = None, joint_map: str | None = None) -> Motion:
    """BVH (with `units` and `joint_map`, see load_bvh) or NPZ by extension."""
    suffix = Path(path).suffix.lower()
    if suffix == ".bvh":
        return load_bvh(path, units, joint_map)
    if suffix == ".npz":
        return load_npz(path)
    raise MotionError(path, "unknown motion format (use .bvh or .npz)")


# -- shared ------------------------------------------------------------------------------------------
def floor_lift(joints: np.ndarray) -> float:
    """(T, 16, 3) joints -> the vertical shift (metres) that puts the 5th percentile over frames of the
    lowest foot joint at FOOT_CLEARANCE_M (how imported motion is placed on the floor)."""
    return FOOT_CLEARANCE_M - float(np.percentile(joints[:, FOOT_JOINTS, 1].min(1), 5))


def check_motion(motion: Motion, path) -> Motion:
    """Sanity of a clip (metres, Y up), else MotionError naming `path`: finite joints; no zero-length
    Neck -> Head; no bone over 1 m (a unit mistake); limb bones (RIGID_BONES) constant within RIGID_TOLERANCE;
    a plausible stature (STATURE_RANGE_M); the head above the feet (Y up) in most frames; after placement
    (floor_lift) the lowest foot within NEAR_FLOOR_M of the floor in NEAR_FLOOR_FRACTION of the frames."""
    j = motion.joints
    if not np.isfinite(j).all():
        bad = np.argwhere(~np.isfinite(j).all(-1))[0]
        raise MotionError(path, f"non-finite joint values (first at frame {bad[0]}, joint {JOINTS[bad[1]]})")
    lengths = bone_lengths(j)
    for child, length in lengths.items():
        if child == "Head" and (length < 1e-4).any():
            raise MotionError(path, "Neck and Head coincide: cannot derive the head orientation")
        if (length > 1.0).any():
            raise MotionError(path, f"bone to {child} is {length.max():.2f} m long: wrong units?")
    for child in RIGID_BONES:
        spread = float(np.ptp(lengths[child]) / max(np.median(lengths[child]), 1e-9))
        if spread > RIGID_TOLERANCE:
            raise MotionError(path, f"bone to {child} changes length by {100 * spread:.0f} % over the clip "
                                    f"(tolerance {100 * RIGID_TOLERANCE:.0f} %)")
    height = stature(j)
    if not STATURE_RANGE_M[0] <= height <= STATURE_RANGE_M[1]:
        raise MotionError(path, f"head-to-ankle length {height:.2f} m is not an adult's "
                                f"({STATURE_RANGE_M[0]:.2f}-{STATURE_RANGE_M[1]:.2f} m): wrong units?")
    feet = j[:, FOOT_JOINTS, 1].min(1)
    if np.mean(j[:, JOINTS.index("Head"), 1] > feet) < 0.5:
        raise MotionError(path, "the head is below the feet in most frames: is Y up?")
    if np.mean(feet + floor_lift(j) < NEAR_FLOOR_M) < NEAR_FLOOR_FRACTION:
        raise MotionError(path, f"the feet are off the floor (> {NEAR_FLOOR_M} m) in more than "
                                f"{100 * (1 - NEAR_FLOOR_FRACTION):.0f} % of the frames")
    return motion


def resample(motion: Motion, fps: float = TARGET_FPS) -> Motion:
    """Linear resampling of positions (and head frames, re-orthonormalised) to `fps`. A rate within 0.1 % of
    `fps` (a rounded BVH Frame Time such as 0.0333333) is taken as `fps` itself."""
    T = motion.joints.shape[0]
    if abs(motion.fps - fps) < 1e-3 * fps or T == 1:
        return Motion(motion.joints, fps, motion.action, motion.head_rot, motion.name)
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
