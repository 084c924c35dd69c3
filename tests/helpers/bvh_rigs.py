"""Small BVH rigs written by the tests: one standing skeleton under every naming convention, and a corpus of
them laid out like the shared mocap folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egopose_pl.data.synthetic.motion_io import load_bvh
from egopose_pl.skeleton import BANDAI_MAP, CMU_3DSMAX_MAP, JOINTS

# A standing rig in metres (x left, y up, z forward): (our joint or an extra joint, parent, offset).
RIG = [
    ("Hips", None, (0, 0.95, 0)), ("Spine", "Hips", (0, 0.25, 0)), ("Neck", "Spine", (0, 0.25, 0)),
    ("Head", "Neck", (0, 0.12, 0)),
    ("LeftArm", "Neck", (0.18, -0.03, 0)), ("LeftForeArm", "LeftArm", (0.28, 0, 0)),
    ("LeftHand", "LeftForeArm", (0.25, 0, 0)),
    ("RightArm", "Neck", (-0.18, -0.03, 0)), ("RightForeArm", "RightArm", (-0.28, 0, 0)),
    ("RightHand", "RightForeArm", (-0.25, 0, 0)),
    ("LeftUpLeg", "Hips", (0.1, -0.05, 0)), ("LeftLeg", "LeftUpLeg", (0, -0.42, 0)),
    ("LeftFoot", "LeftLeg", (0, -0.42, 0)), ("LeftToeBase", "LeftFoot", (0, -0.05, 0.13)),
    ("RightUpLeg", "Hips", (-0.1, -0.05, 0)), ("RightLeg", "RightUpLeg", (0, -0.42, 0)),
    ("RightFoot", "RightLeg", (0, -0.42, 0)), ("RightToeBase", "RightFoot", (0, -0.05, 0.13)),
]
NAMINGS = {
    "motionbuilder": ({n: n for n in JOINTS}, ""),
    "mixamo": ({n: n for n in JOINTS}, "mixamorig:"),
    "3dsmax": (CMU_3DSMAX_MAP, ""),
    "bandai": (BANDAI_MAP, ""),
    "custom": ({n: f"jnt_{i}" for i, n in enumerate(JOINTS)}, ""),  # needs a joint map
}
KNEE_FLEX = 90.0  # degrees about x of LeftLeg in frame 1


def rest_positions() -> dict[str, np.ndarray]:
    """World positions (metres) of the rig's joints at rest, summed along its chains."""
    pos: dict[str, np.ndarray] = {}
    for name, parent, offset in RIG:
        pos[name] = np.array(offset, float) + (pos[parent] if parent else 0.0)
    return pos


def write_bvh(path: Path, naming: str = "motionbuilder", scale: float = 1.0, six_channels: bool = False,
              drop: str | None = None, frames: int = 3, motion_text: str | None = None) -> Path:
    """The RIG under one naming, offsets times `scale` (file units per metre); frame 1 bends the left knee.
    six_channels: every joint also has position channels holding its offset (like the Bandai-Namco files)."""
    names, prefix = NAMINGS[naming]
    rename = {ours: prefix + names[ours] for ours in JOINTS}
    children: dict[str | None, list] = {}
    for joint in RIG:
        if joint[0] != drop:
            children.setdefault(joint[1], []).append(joint)
    lines, channels = ["HIERARCHY"], []

    def emit(joint, depth):
        name, parent, offset = joint
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {rename.get(name, prefix + name)}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(str(v * scale) for v in offset)}")
        six = parent is None or six_channels
        lines.append(f"{pad}  CHANNELS {6 if six else 3} "
                     + ("Xposition Yposition Zposition " if six else "") + "Zrotation Xrotation Yrotation")
        channels.append((name, six, offset))
        kids = children.get(name, [])
        for kid in kids:
            emit(kid, depth + 1)
        if not kids:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 {-0.05 * scale} 0", pad + "  }"])
        lines.append(pad + "}")

    emit(children[None][0], 0)
    rows = []
    for f in range(frames):
        row = []
        for name, six, offset in channels:
            if six:
                row += [v * scale for v in offset]
            row += [0.0, KNEE_FLEX if (f == 1 and name == "LeftLeg") else 0.0, 0.0]
        rows.append(" ".join(f"{v:g}" for v in row))
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333", motion_text or "\n".join(rows)]
    path.write_text("\n".join(lines) + "\n")
    return path


BANDAI_CLIPS = [f"dataset-1_{c}_{s}_001" for c in ("walk", "bow", "run") for s in ("normal", "sad", "old")]


def write_corpus(root: Path, bandai: str = "bandai") -> Path:
    """A nested corpus (root/<bandai>/part*/, root/cmu/, root/mine.npz): 9 Bandai-Namco-named clips, 3 trials
    of CMU subject 05 and 1 of 07, a broken clip, an NPZ clip and a file that is no motion."""
    for k, name in enumerate(BANDAI_CLIPS):
        folder = mkdir(root / bandai / f"part{k % 2}")
        write_bvh(folder / f"{name}.bvh", "bandai", scale=100.0, frames=8)
    mkdir(root / "cmu")
    for name in ("05_01", "05_02", "05_03", "07_01"):
        write_bvh(root / "cmu" / f"{name}.bvh", "3dsmax", scale=1 / 0.05644, frames=8)
    write_bvh(root / "cmu" / "broken.bvh", motion_text="0 0 0")
    m = load_bvh(root / "cmu" / "05_01.bvh", units="cmu")
    np.savez(root / "mine.npz", joints=m.joints, fps=30.0, action="Patting")
    (root / "notes.txt").write_text("not motion")
    return root


def mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path
