"""Procedural kinematic body: per-subject proportions, motion families, forward kinematics.

World frame: metres, Y up, floor at y = 0. Body-local frame: x = the body's left, y = up, z = forward
(right-handed). Joints come out in skeleton.JOINTS order, (T, 16, 3). A head frame is a (3, 3) rotation
whose columns are the head's left, up and forward axes in world coordinates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ...skeleton import JOINTS, PARENT

J = {n: i for i, n in enumerate(JOINTS)}

# Plausible adult bone lengths (metres), 16-joint skeleton, from small adult women to tall men
# (statures ~1.50-1.95 m). The torso (Neck -> UpLeg) range spans rigs whose Neck sits at the base of the
# neck (Mixamo) and rigs whose Neck sits at the top of the thorax, a few cm below the shoulder joints
# (the CMU ASF "lowerneck"), so it starts lower than an anatomical suprasternale-to-hip distance.
ADULT_BONE_RANGE: dict[str, tuple[float, float]] = {
    "Head": (0.08, 0.22),        # Neck -> Head
    "Arm": (0.13, 0.24),         # Neck -> shoulder joint
    "ForeArm": (0.24, 0.37),     # shoulder -> elbow (humerus)
    "Hand": (0.19, 0.30),        # elbow -> wrist (mocap wrist markers sit ~1-2 cm short)
    "UpLeg": (0.32, 0.62),       # Neck -> hip joint
    "Leg": (0.36, 0.52),         # hip -> knee (femur)
    "Foot": (0.34, 0.50),        # knee -> ankle (tibia)
    "ToeBase": (0.10, 0.19),     # ankle -> ball of the foot
}


def bone_kind(child: str) -> str:
    """Key of ADULT_BONE_RANGE for the bone ending at `child` (side stripped)."""
    return child.replace("Left", "").replace("Right", "")


def bone_lengths(joints: np.ndarray) -> dict[str, np.ndarray]:
    """(T, 16, 3) joints -> {child joint name: (T,) length of the bone parent -> child}."""
    return {c: np.linalg.norm(joints[:, J[c]] - joints[:, J[p]], axis=-1) for c, p in PARENT.items()}


# -- rotations ----------------------------------------------------------------------------------------
def rot_x(a):
    """(..., 3, 3) rotations about x by angles a (radians, any shape)."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a):
    """(..., 3, 3) rotations about y by angles a (radians, any shape)."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a):
    """(..., 3, 3) rotations about z by angles a (radians, any shape)."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def head_frame_from_joints(joints: np.ndarray) -> np.ndarray:
    """(T, 16, 3) joints -> (T, 3, 3) head frames: up = Neck -> Head, left = RightArm -> LeftArm made
    orthogonal to up, forward = left x up."""
    up = joints[:, J["Head"]] - joints[:, J["Neck"]]
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    left = joints[:, J["LeftArm"]] - joints[:, J["RightArm"]]
    left -= (left * up).sum(-1, keepdims=True) * up
    left /= np.linalg.norm(left, axis=-1, keepdims=True)
    fwd = np.cross(left, up)
    return np.stack([left, up, fwd], -1)


# -- subjects -----------------------------------------------------------------------------------------
@dataclass
class BodyShape:
    """Per-subject proportions (metres) and part radii (metres, scaled by build)."""

    height: float
    build: str  # "slim" | "full"
    lengths: dict = field(default_factory=dict)
    radii: dict = field(default_factory=dict)


def random_body(rng: np.random.Generator) -> BodyShape:
    """Height 1.55-1.89 m, slim or full build, each proportion jittered by +-4 %."""
    h = float(rng.uniform(1.55, 1.89))
    build = "full" if rng.random() < 0.4 else "slim"
    j = lambda: float(rng.uniform(0.96, 1.04))  # noqa: E731
    wide = 1.08 if build == "full" else 1.0
    L = {
        "spine": 0.30 * h * j(), "neck": 0.062 * h * j(),
        "shoulder_w": 0.098 * h * j() * wide, "shoulder_drop": 0.025 * h,
        "upper_arm": 0.165 * h * j(), "forearm": 0.142 * h * j(),
        "hip_w": 0.052 * h * j() * wide, "thigh": 0.245 * h * j(), "shin": 0.238 * h * j(),
        "foot": 0.080 * h * j(), "ankle_h": 0.036 * h, "toe_h": 0.014 * h,
    }
    s = h / 1.75
    f_t, f_l = (1.25, 1.12) if build == "full" else (1.0, 1.0)
    f_t *= float(rng.uniform(0.92, 1.08))
    R = {"torso": 0.08 * s * f_t, "chest": 0.09 * s * f_t, "shoulder": 0.055 * s * f_l,
         "upper_arm": (0.050 * s * f_l, 0.040 * s * f_l), "forearm": (0.040 * s * f_l, 0.030 * s),
         "hand": (0.034 * s, 0.026 * s), "pelvis": 0.09 * s * f_t,
         "thigh": (0.085 * s * f_t, 0.058 * s * f_l), "shin": (0.056 * s * f_l, 0.040 * s),
         "foot": (0.042 * s, 0.036 * s)}
    return BodyShape(h, build, L, R)


# -- motion families ----------------------------------------------------------------------------------
# family -> official clip name (actions.CLIP_CATEGORY), so every sample gets an action category.
FAMILIES: dict[str, str] = {
    "walking": "walking", "gesticulating": "Arm_Gesture", "greeting": "Standing_Greeting",
    "waving": "Waving_Gesture", "talking": "Talking", "reaching": "Reaching_Out",
    "upper_stretching": "upper_stretching", "lower_stretching": "lower_stretching",
    "crouching": "lower_stretching", "patting": "Patting", "boxing": "Boxing",
}

# Families added for the actions of the other egocentric test sets (Mo2Cap2: walking, sitting, crawling,
# crouching, boxing, dancing, stretching, waving) and running, jumping, kicking; they fit no official
# category, so their action is their own name (category None). Not in the generator's default set (FAMILIES,
# whose output stays byte-identical); WIDE_FAMILIES is both.
EXTRA_FAMILIES: dict[str, str] = {f: f for f in ("sitting", "crawling", "running", "jumping", "kicking", "dancing")}
WIDE_FAMILIES: dict[str, str] = {**FAMILIES, **EXTRA_FAMILIES}
# Forward speed (m/s, uniform range) of the families that travel.
FAMILY_SPEED: dict[str, tuple[float, float]] = {"walking": (1.0, 1.4), "running": (2.5, 3.5),
                                                "crawling": (0.2, 0.5), "jumping": (0.0, 0.8)}

DOFS = ("heading", "pitch", "roll", "twist", "head_pitch", "head_yaw", "head_roll",
        "sh_flex_L", "sh_abd_L", "sh_rot_L", "elbow_L", "sh_flex_R", "sh_abd_R", "sh_rot_R", "elbow_R",
        "hip_flex_L", "hip_abd_L", "knee_L", "ankle_L", "hip_flex_R", "hip_abd_R", "knee_R", "ankle_R")
# Anatomical limits in degrees (heading is free).
LIMITS: dict[str, tuple[float, float]] = {
    "pitch": (-15, 95), "roll": (-25, 25), "twist": (-45, 45),
    "head_pitch": (-30, 70), "head_yaw": (-60, 60), "head_roll": (-25, 25),
    "sh_flex": (-45, 180), "sh_abd": (-15, 170), "sh_rot": (-60, 80), "elbow": (0, 150),
    "hip_flex": (-25, 125), "hip_abd": (-10, 45), "knee": (0, 150), "ankle": (-25, 45),
}


def _osc(rng, t, amp, f_lo=0.2, f_hi=0.8):
    """Smooth random oscillation: two sinusoids with random frequencies (Hz) and phases, peak ~amp."""
    out = np.zeros_like(t)
    for w in (0.65, 0.35):
        out += w * amp * np.sin(2 * np.pi * rng.uniform(f_lo, f_hi) * t + rng.uniform(0, 2 * np.pi))
    return out


def family_angles(family: str, t: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Joint-angle trajectories (degrees, each (T,)) for one motion family at times t (s). The families that
    leave the floor (running, jumping) also give "lift": (T,) metres the body rises above the floor."""
    a = _relaxed_stance(t, rng)
    side = "L" if rng.random() < 0.5 else "R"
    other = "R" if side == "L" else "L"
    if family in _FAMILY_MOTIONS:
        _FAMILY_MOTIONS[family](family, t, rng, a, side, other)
    elif family in EXTRA_FAMILIES:
        _extra_family(family, t, rng, a, side, other)
    elif family != "standing":
        raise ValueError(f"unknown motion family {family!r} (known: {sorted(WIDE_FAMILIES)})")
    _clip_to_limits(a)
    return a


def _relaxed_stance(t: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Every DOF's angles (degrees, (T,)) of a relaxed standing wearer: looking down, small random sway."""
    T = t.shape[0]
    z = np.zeros(T)
    a = {d: z.copy() for d in DOFS}
    base_head = rng.uniform(5, 35)  # how far down the wearer looks
    a["head_pitch"] = base_head + _osc(rng, t, 8)
    a["head_yaw"] = _osc(rng, t, 12, 0.1, 0.4)
    a["head_roll"] = _osc(rng, t, 4)
    a["pitch"] = rng.uniform(-3, 8) + _osc(rng, t, 3)
    a["roll"] = _osc(rng, t, 3)
    a["twist"] = _osc(rng, t, 6)
    for s in "LR":  # relaxed stance
        a[f"sh_flex_{s}"] = rng.uniform(0, 15) + _osc(rng, t, 6)
        a[f"sh_abd_{s}"] = rng.uniform(5, 15) + _osc(rng, t, 4)
        a[f"sh_rot_{s}"] = rng.uniform(0, 30) + _osc(rng, t, 6)
        a[f"elbow_{s}"] = rng.uniform(10, 35) + _osc(rng, t, 8)
        a[f"hip_flex_{s}"] = rng.uniform(-3, 6) + _osc(rng, t, 3)
        a[f"hip_abd_{s}"] = rng.uniform(2, 9) + _osc(rng, t, 2)
        a[f"knee_{s}"] = rng.uniform(2, 10) + _osc(rng, t, 3)
        a[f"ankle_{s}"] = _osc(rng, t, 3)
    return a


def _clip_to_limits(a: dict[str, np.ndarray]) -> None:
    """Every DOF but heading clipped in place to its anatomical LIMITS (degrees)."""
    for d in DOFS:
        if d == "heading":
            continue
        lo, hi = LIMITS[d.rsplit("_", 1)[0] if d[-2:] in ("_L", "_R") else d]
        a[d] = np.clip(a[d], lo, hi)


def _walking(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Walking at 0.8-1.0 strides/s: the legs in antiphase, each arm swinging against its leg, the trunk twisting."""
    f = rng.uniform(0.8, 1.0)  # strides per second
    ph = 2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)
    for s, sign in (("L", 1), ("R", -1)):
        p = ph if sign > 0 else ph + np.pi
        a[f"hip_flex_{s}"] = 8 + 22 * np.sin(p)
        a[f"knee_{s}"] = 8 + 28 * np.clip(np.sin(p + 1.6), 0, None) ** 1.5 + 10 * np.clip(np.sin(p + 0.6), 0, None)
        a[f"ankle_{s}"] = 8 * np.sin(p - 0.8)
        a[f"sh_flex_{s}"] = 5 - 20 * np.sin(p)
        a[f"elbow_{s}"] = 20 + 12 * np.clip(-np.sin(p), 0, None)
    a["twist"] = 6 * np.sin(ph)


def _gesticulating(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Gesticulating / talking: one or both arms (60 %) gesture at 0.4-1.5 Hz, 35 / 15 degrees; talking nods."""
    amp = 35 if family == "gesticulating" else 15
    for s in ("LR" if rng.random() < 0.6 else side):
        a[f"sh_flex_{s}"] = rng.uniform(20, 50) + _osc(rng, t, amp, 0.4, 1.5)
        a[f"sh_abd_{s}"] = rng.uniform(10, 35) + _osc(rng, t, amp * 0.6, 0.4, 1.5)
        a[f"elbow_{s}"] = rng.uniform(60, 100) + _osc(rng, t, amp, 0.4, 1.5)
        a[f"sh_rot_{s}"] = rng.uniform(10, 45) + _osc(rng, t, 15, 0.3, 1.0)
    if family == "talking":
        a["head_pitch"] += _osc(rng, t, 6, 0.8, 2.0)


def _greeting(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Greeting / waving: one arm raised, its elbow waving at 1.5-2.5 Hz; greeting also bows at 0.3 Hz."""
    a[f"sh_flex_{side}"] = rng.uniform(60, 110) + _osc(rng, t, 10)
    a[f"sh_abd_{side}"] = rng.uniform(40, 80) + _osc(rng, t, 8)
    a[f"sh_rot_{side}"] = rng.uniform(-40, -10) + _osc(rng, t, 5)
    a[f"elbow_{side}"] = rng.uniform(60, 90) + 25 * np.sin(2 * np.pi * rng.uniform(1.5, 2.5) * t)
    if family == "greeting":
        a["pitch"] += 12 * np.clip(np.sin(2 * np.pi * 0.3 * t), 0, None)


def _reaching(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Reaching: one arm reaches out and back at 0.25-0.5 Hz, the trunk leaning and the head looking down with it."""
    reach = 0.5 - 0.5 * np.cos(2 * np.pi * rng.uniform(0.25, 0.5) * t)
    a[f"sh_flex_{side}"] = 20 + reach * rng.uniform(50, 110)
    a[f"sh_abd_{side}"] = 10 + reach * rng.uniform(-10, 40)
    a[f"elbow_{side}"] = 70 * (1 - reach) + 10
    a["pitch"] += reach * rng.uniform(0, 35)
    a["head_pitch"] += reach * 10


def _upper_stretching(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Upper stretching: both arms raised overhead and lowered at 0.15-0.35 Hz, the trunk rolling and twisting."""
    lift = 0.5 - 0.5 * np.cos(2 * np.pi * rng.uniform(0.15, 0.35) * t)
    for s in "LR":
        a[f"sh_flex_{s}"] = 10 + lift * rng.uniform(120, 170)
        a[f"sh_abd_{s}"] = 10 + lift * rng.uniform(0, 40)
        a[f"elbow_{s}"] = 20 + 30 * (1 - lift)
    a["roll"] += lift * rng.uniform(-18, 18)
    a["twist"] += _osc(rng, t, 20, 0.1, 0.3)


def _lower_stretching(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Lower stretching / crouching: a squat (always when crouching), else a lunge or toe touch, at 0.15-0.4 Hz."""
    down = 0.5 - 0.5 * np.cos(2 * np.pi * rng.uniform(0.15, 0.4) * t)
    if family == "crouching" or rng.random() < 0.5:  # squat / crouch
        depth = rng.uniform(60, 115)
        for s in "LR":
            a[f"hip_flex_{s}"] = 5 + down * depth
            a[f"knee_{s}"] = 5 + down * depth * 1.25
            a[f"ankle_{s}"] = -down * depth * 0.35
            a[f"hip_abd_{s}"] = 8 + down * 10
            a[f"sh_flex_{s}"] = 10 + down * rng.uniform(30, 80)
        a["pitch"] += down * depth * 0.35
    else:  # lunge on one side, or toe touch
        a[f"hip_flex_{side}"] = 5 + down * 70
        a[f"knee_{side}"] = 5 + down * 85
        a[f"hip_flex_{other}"] = -down * 20
        a[f"knee_{other}"] = 5 + down * 30
        a["pitch"] += down * rng.uniform(10, 60)
        for s in "LR":
            a[f"sh_flex_{s}"] = 10 + down * 50


def _patting(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Patting: bent forward 15-40 degrees, one hand patting at 1.5-3 Hz, the knees and hips a little bent."""
    a["pitch"] += rng.uniform(15, 40)
    a[f"sh_flex_{side}"] = rng.uniform(45, 75) + 6 * np.sin(2 * np.pi * rng.uniform(1.5, 3.0) * t)
    a[f"elbow_{side}"] = rng.uniform(20, 50) + 15 * np.sin(2 * np.pi * rng.uniform(1.5, 3.0) * t)
    a["head_pitch"] += 10
    for s in "LR":
        a[f"knee_{s}"] += rng.uniform(5, 25)
        a[f"hip_flex_{s}"] += rng.uniform(5, 20)


def _boxing(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """Boxing: alternating punches at 0.8-1.6 Hz from a guard, the knees bent, the trunk twisting with them."""
    f = rng.uniform(0.8, 1.6)
    for s, phase in (("L", 0.0), ("R", np.pi)):
        punch = np.clip(np.sin(2 * np.pi * f * t + phase), 0, None) ** 2
        a[f"sh_flex_{s}"] = 45 + punch * 40
        a[f"sh_abd_{s}"] = 25 - punch * 15
        a[f"sh_rot_{s}"] = 50 + _osc(rng, t, 8)
        a[f"elbow_{s}"] = 120 - punch * 105
        a[f"knee_{s}"] = 15 + _osc(rng, t, 6, 0.5, 1.5)
        a[f"hip_flex_{s}"] = 10 + _osc(rng, t, 6, 0.5, 1.5)
    a["hip_abd_L"] += 8
    a["hip_abd_R"] += 8
    a["twist"] = 20 * np.sin(2 * np.pi * f * t)
    a["pitch"] += 8


# family -> its angles (written into the relaxed stance); EXTRA_FAMILIES go to _extra_family
_FAMILY_MOTIONS: dict[str, Callable[..., None]] = {
    "walking": _walking, "gesticulating": _gesticulating, "talking": _gesticulating, "greeting": _greeting,
    "waving": _greeting, "reaching": _reaching, "upper_stretching": _upper_stretching,
    "lower_stretching": _lower_stretching, "crouching": _lower_stretching, "patting": _patting, "boxing": _boxing,
}


def _extra_family(family: str, t: np.ndarray, rng: np.random.Generator, a: dict, side: str, other: str) -> None:
    """EXTRA_FAMILIES' angles (degrees) written into `a` over the relaxed stance; "lift" (metres) for flight."""
    if family == "running":
        f = rng.uniform(1.3, 1.6)  # strides per second
        ph = 2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)
        for s, p in (("L", ph), ("R", ph + np.pi)):
            a[f"hip_flex_{s}"] = 20 + 35 * np.sin(p)
            a[f"knee_{s}"] = 25 + 65 * np.clip(np.sin(p + 1.2), 0, None) ** 0.8 + 15 * np.clip(np.sin(p + 0.3), 0, None)
            a[f"ankle_{s}"] = 12 * np.sin(p - 0.8)
            a[f"sh_flex_{s}"] = 15 - 45 * np.sin(p)
            a[f"elbow_{s}"] = rng.uniform(70, 110) + 20 * np.sin(p)
        a["pitch"] += rng.uniform(0, 20)
        a["twist"] = 10 * np.sin(ph)
        a["lift"] = 0.07 * np.clip(np.sin(2 * ph - 0.5), 0, None)
    elif family == "jumping":
        period = rng.uniform(0.8, 1.2)
        u = (t / period + rng.uniform(0, 1)) % 1.0
        crouch = np.where(u < 0.4, np.sin(np.pi * u / 0.4) ** 2, 0.0)
        s_air = np.clip((u - 0.45) / 0.4, 0, 1)
        air = 4 * s_air * (1 - s_air)  # 0 on the ground, 1 at the top of the jump
        raise_arms = np.sin(np.pi * np.clip((u - 0.3) / 0.7, 0, 1)) ** 2  # swung up from the crouch on
        depth = rng.uniform(50, 80)
        for s in "LR":
            a[f"hip_flex_{s}"] = 5 + crouch * depth + air * 10
            a[f"knee_{s}"] = 5 + crouch * depth * 1.25 + air * 15
            a[f"ankle_{s}"] = -crouch * depth * 0.35
            a[f"sh_flex_{s}"] = 10 - crouch * 40 + raise_arms * rng.uniform(60, 150)
            a[f"elbow_{s}"] = 15 + air * 20
        a["pitch"] += crouch * 25
        a["lift"] = air * rng.uniform(0.1, 0.3)
    elif family == "kicking":
        period = rng.uniform(1.2, 2.0)
        k = np.clip(np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi)), 0, None) ** 3
        a[f"hip_flex_{side}"] = 5 + k * rng.uniform(60, 100)
        a[f"knee_{side}"] = 15 + 280 * k * (1 - k)  # chambered (85) half way, extended at the top
        a[f"knee_{other}"] = rng.uniform(20, 40) + 5 * k
        a[f"hip_flex_{other}"] = rng.uniform(15, 30)  # a fighting stance on the support leg
        for s in "LR":
            a[f"sh_flex_{s}"] = rng.uniform(30, 50) + _osc(rng, t, 8)
            a[f"sh_abd_{s}"] = rng.uniform(15, 30)
            a[f"elbow_{s}"] = rng.uniform(40, 120) + _osc(rng, t, 25)
        a["pitch"] += rng.uniform(0, 10) - k * rng.uniform(0, 15)  # leaning back into the kick
    elif family == "sitting":
        for s in "LR":
            a[f"hip_flex_{s}"] = rng.uniform(80, 100) + _osc(rng, t, 3)
            a[f"knee_{s}"] = rng.uniform(80, 105) + _osc(rng, t, 6)
            a[f"hip_abd_{s}"] = rng.uniform(5, 20) + _osc(rng, t, 3)
            a[f"ankle_{s}"] = rng.uniform(-10, 10)
            a[f"sh_flex_{s}"] = rng.uniform(15, 45) + _osc(rng, t, 10)
            a[f"elbow_{s}"] = rng.uniform(50, 100) + _osc(rng, t, 15)
        a[f"sh_flex_{side}"] += _osc(rng, t, 25, 0.3, 1.0)  # gesturing with one hand
        a["pitch"] = rng.uniform(-5, 20) + _osc(rng, t, 4)
    elif family == "crawling":
        f = rng.uniform(0.5, 0.9)  # cycles per second
        ph = 2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)
        pitch = rng.uniform(78, 92)
        a["pitch"] = pitch + _osc(rng, t, 3)
        a["head_pitch"] = rng.uniform(-30, -10) + _osc(rng, t, 6)  # looking ahead, not at the floor
        for s, p in (("L", ph), ("R", ph + np.pi)):
            a[f"hip_flex_{s}"] = rng.uniform(0, 15) + 15 * np.sin(p)
            a[f"knee_{s}"] = rng.uniform(85, 100) + 10 * np.sin(p + 0.5)
            a[f"ankle_{s}"] = rng.uniform(35, 45)  # instep towards the floor
            a[f"sh_flex_{s}"] = pitch + 15 * np.sin(p + np.pi)  # arms vertical under the shoulders
            a[f"sh_abd_{s}"] = rng.uniform(5, 15)
            a[f"elbow_{s}"] = rng.uniform(0, 15)
    elif family == "dancing":
        f = rng.uniform(1.6, 2.2)  # beats per second
        beat = np.clip(np.sin(2 * np.pi * f * t), 0, None)
        dip = np.clip(_osc(rng, t, 45, 0.2, 0.6), 0, None)  # slow deep knee bends
        for s in "LR":
            a[f"knee_{s}"] = rng.uniform(10, 30) + 15 * beat + dip
            a[f"hip_flex_{s}"] = 0.7 * a[f"knee_{s}"]
            a[f"hip_abd_{s}"] = rng.uniform(5, 15) + _osc(rng, t, 5, f / 2, f)
            a[f"sh_flex_{s}"] = rng.uniform(10, 70) + _osc(rng, t, 60, f / 2, f)
            a[f"sh_abd_{s}"] = rng.uniform(20, 70) + _osc(rng, t, 40, f / 2, f)
            a[f"elbow_{s}"] = rng.uniform(10, 70) + _osc(rng, t, 55, f / 2, f)
        a["twist"] = 25 * np.sin(np.pi * f * t + rng.uniform(0, 2 * np.pi))
        a["roll"] = 8 * np.sin(np.pi * f * t)
        a["pitch"] += np.clip(_osc(rng, t, 25, 0.2, 0.6), 0, None)
        a["head_pitch"] += _osc(rng, t, 12, f / 2, f)


@dataclass
class Motion:
    """A joint trajectory in the world (metres, Y up). joints (T, 16, 3); head_rot (T, 3, 3) or None
    (then derived from the joints); fps frames per second; action a clip name or None."""

    joints: np.ndarray
    fps: float
    action: str | None = None
    head_rot: np.ndarray | None = None
    name: str = ""

    def head_frames(self) -> np.ndarray:
        return self.head_rot if self.head_rot is not None else head_frame_from_joints(self.joints)


def forward_kinematics(body: BodyShape, ang: dict[str, np.ndarray],
                       root_xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (degrees, (T,) each) + root floor position (T, 2) -> joints (T, 16, 3), head frames (T, 3, 3).

    The body is lowered or raised each frame so its lowest foot joint rests on the floor.
    """
    L = body.lengths
    r = {k: np.radians(v) for k, v in ang.items()}
    T = root_xz.shape[0]
    R_pelvis = rot_y(r["heading"])
    R_torso = R_pelvis @ rot_y(r["twist"]) @ rot_x(r["pitch"]) @ rot_z(r["roll"])
    v = lambda x, y, z: np.broadcast_to(np.array([x, y, z], np.float64), (T, 3))  # noqa: E731
    app = lambda R, x: np.einsum("tij,tj->ti", R, x)  # noqa: E731
    out = np.zeros((T, len(JOINTS), 3))
    pelvis = np.zeros((T, 3))
    neck = pelvis + app(R_torso, v(0, L["spine"], 0))
    out[:, J["Neck"]] = neck
    R_head = R_torso @ rot_y(r["head_yaw"]) @ rot_x(r["head_pitch"]) @ rot_z(r["head_roll"])
    out[:, J["Head"]] = neck + app(R_torso @ rot_x(0.5 * r["head_pitch"]), v(0, L["neck"], 0.01))
    down = v(0, -1, 0)
    for s, sg in (("Left", 1.0), ("Right", -1.0)):
        k = s[0]
        sh = neck + app(R_torso, v(sg * L["shoulder_w"], -L["shoulder_drop"], 0))
        R_arm = R_torso @ rot_x(-r[f"sh_flex_{k}"]) @ rot_z(sg * r[f"sh_abd_{k}"]) @ rot_y(-sg * r[f"sh_rot_{k}"])
        elbow = sh + app(R_arm, down) * L["upper_arm"]
        wrist = elbow + app(R_arm @ rot_x(-r[f"elbow_{k}"]), down) * L["forearm"]
        out[:, J[f"{s}Arm"]], out[:, J[f"{s}ForeArm"]], out[:, J[f"{s}Hand"]] = sh, elbow, wrist
        hip = pelvis + app(R_pelvis, v(sg * L["hip_w"], 0, 0))
        R_thigh = R_pelvis @ rot_x(-r[f"hip_flex_{k}"]) @ rot_z(sg * r[f"hip_abd_{k}"])
        knee = hip + app(R_thigh, down) * L["thigh"]
        R_shin = R_thigh @ rot_x(r[f"knee_{k}"])
        ankle = knee + app(R_shin, down) * L["shin"]
        toe = ankle + app(R_shin @ rot_x(r[f"ankle_{k}"]), v(0, -0.3, 0.954)) * L["foot"]
        (out[:, J[f"{s}UpLeg"]], out[:, J[f"{s}Leg"]],
         out[:, J[f"{s}Foot"]], out[:, J[f"{s}ToeBase"]]) = hip, knee, ankle, toe
    feet = [J["LeftFoot"], J["RightFoot"], J["LeftToeBase"], J["RightToeBase"]]
    clear = np.array([L["ankle_h"], L["ankle_h"], L["toe_h"], L["toe_h"]])
    lift = -(out[:, feet, 1] - clear).min(axis=1)
    out[:, :, 1] += lift[:, None]
    out[:, :, 0] += root_xz[:, None, 0]
    out[:, :, 2] += root_xz[:, None, 1]
    return out, R_head


def procedural_motion(body: BodyShape, family: str, frames: int, rng: np.random.Generator, fps: float = 30.0) -> Motion:
    """`frames` frames of one motion family (a WIDE_FAMILIES key), facing a random direction at a random floor
    position, travelling forward at FAMILY_SPEED where it has one."""
    t = np.arange(frames) / fps
    ang = family_angles(family, t, rng)
    lift = ang.pop("lift", None)
    heading0 = rng.uniform(-np.pi, np.pi)
    turn = np.radians(rng.uniform(-15, 15)) * t  # slow turning
    ang["heading"] = np.degrees(heading0 + turn)
    start = rng.uniform(-1.0, 1.0, size=2)
    speed = rng.uniform(*FAMILY_SPEED[family]) if family in FAMILY_SPEED else 0.0
    h = np.radians(ang["heading"])
    vel = np.stack([np.sin(h), np.cos(h)], -1) * speed / fps  # forward = +z rotated by the heading
    root = start + np.cumsum(vel, axis=0) - vel[0]
    joints, head = forward_kinematics(body, ang, root)
    if lift is not None:
        joints[:, :, 1] += lift[:, None]
    return Motion(joints.astype(np.float64), fps, WIDE_FAMILIES.get(family), head, family)
