"""Motion: procedural families, BVH import on the real CMU files, the NPZ format, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egopose_pl.actions import action_category
from egopose_pl.data.synthetic.body import (
    ADULT_BONE_RANGE,
    EXTRA_FAMILIES,
    FAMILIES,
    FAMILY_SPEED,
    bone_kind,
    bone_lengths,
    head_frame_from_joints,
    procedural_motion,
    random_body,
)
from egopose_pl.data.synthetic.motion_io import CMU_UNIT_M, MotionError, load_bvh, load_motion, load_npz
from egopose_pl.skeleton import JOINTS

CMU = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap" / "cmu"
J = {n: i for i, n in enumerate(JOINTS)}


def _cmu(name: str) -> Path:
    path = CMU / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


def _check_plausible_adult(joints: np.ndarray, where: str):
    for child, length in bone_lengths(joints).items():
        lo, hi = ADULT_BONE_RANGE[bone_kind(child)]
        med = float(np.median(length))
        assert 0.95 * lo <= med <= 1.05 * hi, f"{where}: bone to {child} is {med:.3f} m, adult range {lo}-{hi}"


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_procedural_families(family):
    rng = np.random.default_rng(1)
    body = random_body(rng)
    m = procedural_motion(body, family, 60, rng)
    assert m.joints.shape == (60, 16, 3) and np.isfinite(m.joints).all()
    assert action_category(m.action) is not None, m.action
    # rigid limbs (Neck -> UpLeg spans the bending spine, like the dropped spine chain of the real rig)
    for child, length in bone_lengths(m.joints).items():
        assert np.ptp(length) < (0.05 if child.endswith("UpLeg") else 1e-6), child
    _check_plausible_adult(m.joints, family)
    # feet on the floor, head above the neck, smooth (30 fps: < 15 cm per frame for every joint)
    feet = m.joints[:, [J["LeftFoot"], J["RightFoot"], J["LeftToeBase"], J["RightToeBase"]], 1].min(1)
    assert np.all(feet > 0.0) and np.all(feet < 0.08)
    assert np.all(m.joints[:, J["Head"], 1] > m.joints[:, J["Neck"], 1] - 0.05)
    assert np.abs(np.diff(m.joints, axis=0)).max() < 0.15
    # the left arm is on the body's left: head frame x (left) points from RightArm to LeftArm
    side = ((m.joints[:, J["LeftArm"]] - m.joints[:, J["RightArm"]]) * m.head_rot[:, :, 0]).sum(-1)
    assert np.all(side > 0)


@pytest.mark.parametrize("family", sorted(EXTRA_FAMILIES))
def test_extra_families(family):
    rng = np.random.default_rng(2)
    body = random_body(rng)
    m = procedural_motion(body, family, 90, rng)
    j = m.joints
    assert j.shape == (90, 16, 3) and np.isfinite(j).all()
    assert m.action == family and action_category(m.action) is None  # no official category fits
    for child, length in bone_lengths(j).items():  # Neck -> UpLeg spans the spine, which bends and twists
        assert np.ptp(length) < (0.08 if child.endswith("UpLeg") else 1e-6), child
    _check_plausible_adult(j, family)
    feet = j[:, [J["LeftFoot"], J["RightFoot"], J["LeftToeBase"], J["RightToeBase"]], 1].min(1)
    assert feet.min() > 0.0 and feet.min() < 0.08  # on the floor at least once, never below it
    if family in ("running", "jumping"):  # flight
        assert feet.max() > (0.15 if family == "jumping" else 0.05)
    else:
        assert feet.max() < 0.08
    assert np.abs(np.diff(j, axis=0)).max() < 0.4
    travelled = np.linalg.norm(j[-1, J["Neck"], [0, 2]] - j[0, J["Neck"], [0, 2]]) / 3.0  # m/s over 3 s
    lo, hi = FAMILY_SPEED.get(family, (0.0, 0.0))
    assert 0.7 * lo <= travelled <= hi + 0.1, travelled
    neck = j[:, J["Neck"], 1]
    knees = j[:, [J["LeftLeg"], J["RightLeg"]], 1]
    if family == "crawling":  # on all fours: the neck low, hands and knees near the floor
        assert neck.max() < 0.9 and j[:, [J["LeftHand"], J["RightHand"]], 1].min() < 0.15 and knees.max() < 0.3
    elif family == "sitting":  # thighs level: the knees at hip height
        hips = j[:, [J["LeftUpLeg"], J["RightUpLeg"]], 1]
        assert np.abs(knees - hips).max() < 0.15 and neck.max() < 1.2
    else:
        assert neck.min() > (0.8 if family == "jumping" else 1.0)  # a jump starts from a crouch
    side = ((j[:, J["LeftArm"]] - j[:, J["RightArm"]]) * m.head_rot[:, :, 0]).sum(-1)
    assert np.all(side > 0)


def test_random_bodies_cover_heights_and_builds():
    rng = np.random.default_rng(0)
    bodies = [random_body(rng) for _ in range(200)]
    heights = np.array([b.height for b in bodies])
    assert heights.min() >= 1.55 and heights.max() <= 1.89 and np.ptp(heights) > 0.25
    assert {b.build for b in bodies} == {"slim", "full"}


@pytest.mark.parametrize("name", ["01_01.bvh", "131_01.bvh", "131_02.bvh", "131_03.bvh"])
def test_bvh_cmu_both_naming_styles(name):
    path = _cmu(name)
    m = load_bvh(path)
    frames_120 = int(path.read_text().split("Frames:")[1].split()[0])
    assert m.fps == 30.0
    assert m.joints.shape[0] == (frames_120 - 1) // 4 + 1  # 120 fps -> 30 fps over the same duration
    assert abs(CMU_UNIT_M - 0.05644) < 1e-5
    _check_plausible_adult(m.joints, name)
    neck_height = np.median(m.joints[:, J["Neck"], 1] - m.joints[:, J["LeftToeBase"], 1])
    assert 1.0 < neck_height < 1.6, neck_height  # metres, so the unit scale is right
    # Y up and left is left: head frames are rotations, the head is above the neck
    h = head_frame_from_joints(m.joints)
    assert np.allclose(np.linalg.det(h), 1.0, atol=1e-6)
    assert np.median(m.joints[:, J["Head"], 1] - m.joints[:, J["Neck"], 1]) > 0.1


def test_bvh_resampling_matches_source_frames():
    path = _cmu("131_01.bvh")
    m30 = load_bvh(path)
    from egopose_pl.data.synthetic import motion_io

    joints, motion, frame_time = motion_io._parse_bvh(path.read_text(), path)
    raw = motion_io._bvh_world_positions(joints, motion) * CMU_UNIT_M
    names = [j[0] for j in joints]
    lwrist = raw[::4, names.index("LeftWrist")]  # every 4th frame at 120 fps is a 30 fps frame
    assert np.allclose(m30.joints[:, J["LeftHand"]], lwrist[: m30.joints.shape[0]], atol=1e-4)


def _write_bvh(path: Path, names=("Hips", "LeftUpLeg"), values="0 0 0 0 0 0 0 0 0\n0 0 0 0 0 0 0 0 0"):
    text = f"""HIERARCHY
ROOT {names[0]}
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT {names[1]}
  {{
    OFFSET 1 -2 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {{
      OFFSET 0 -5 0
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.0333333
{values}
"""
    path.write_text(text)
    return path


def test_bad_bvh_files(tmp_path):
    with pytest.raises(MotionError, match="match no known BVH naming"):
        load_bvh(_write_bvh(tmp_path / "unknown.bvh"))
    with pytest.raises(MotionError, match="non-finite"):
        load_bvh(_write_bvh(tmp_path / "nan.bvh", values="0 0 nan 0 0 0 0 0 0\n0 0 0 0 0 0 0 0 0"))
    with pytest.raises(MotionError, match="expected 2 frames x 9 channels"):
        load_bvh(_write_bvh(tmp_path / "short.bvh", values="0 0 0 0 0 0 0 0 0"))
    (tmp_path / "junk.bvh").write_text("hello")
    with pytest.raises(MotionError, match="junk.bvh"):
        load_bvh(tmp_path / "junk.bvh")
    # a real file with a renamed joint names what is missing
    src = _cmu("01_01.bvh").read_text().replace("JOINT LeftForeArm", "JOINT LeftWing")
    (tmp_path / "renamed.bvh").write_text(src)
    with pytest.raises(MotionError, match="LeftForeArm"):
        load_bvh(tmp_path / "renamed.bvh")


def _procedural(frames=40, fps=60.0):
    rng = np.random.default_rng(3)
    body = random_body(rng)
    return procedural_motion(body, "waving", frames, rng, fps=fps)


def test_npz_roundtrip_resamples_to_30fps(tmp_path):
    m = _procedural(41, 60.0)
    np.savez(tmp_path / "m.npz", joints=m.joints, fps=60.0, action="Waving_Gesture", head_rot=m.head_rot)
    out = load_motion(tmp_path / "m.npz")
    assert out.fps == 30.0 and out.joints.shape == (21, 16, 3)
    assert np.allclose(out.joints, m.joints[::2]) and np.allclose(out.head_rot, m.head_rot[::2], atol=1e-9)
    assert out.action == "Waving_Gesture" and action_category(out.action) == 0
    # without head_rot the head frame follows from the joints
    np.savez(tmp_path / "plain.npz", joints=m.joints[:, :, :], fps=np.float32(60))
    plain = load_npz(tmp_path / "plain.npz")
    assert plain.head_rot is None and plain.action is None
    assert np.allclose(plain.head_frames(), head_frame_from_joints(plain.joints))


@pytest.mark.parametrize("bad, message", [
    ({"joints": np.zeros((5, 15, 3)), "fps": 30}, r"\(T, 16, 3\)"),
    ({"joints": np.full((5, 16, 3), np.nan), "fps": 30}, "non-finite"),
    ({"joints": None, "fps": 30}, "missing 'joints'"),
    ({"joints": "ok", "fps": -1}, "'fps' must be one positive number"),
    ({"joints": "ok", "fps": 30, "head_rot": np.ones((5, 3, 3))}, "rotations"),
    ({"joints": "ok", "fps": 30, "head_rot": np.tile(np.eye(3), (4, 1, 1))}, r"\(T, 3, 3\)"),
    ({"joints": "ok", "fps": 30, "pelvis": np.zeros(3)}, "unknown keys"),
    ({"joints": "ok", "fps": 30, "action": np.array([1, 2])}, "'action' must be one string"),
    ({"joints": "ok", "fps": 30, "scale_cm": None, "_units": None}, None),
])
def test_bad_npz_files(tmp_path, bad, message):
    good = _procedural(5, 30.0).joints
    arrays = {k: (good if isinstance(v, str) else v) for k, v in bad.items() if v is not None}
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    if message is None:  # keys given as None are simply absent: a valid file
        assert load_npz(path).joints.shape == (5, 16, 3)
        return
    with pytest.raises(MotionError, match=message) as err:
        load_npz(path)
    assert "bad.npz" in str(err.value)


def test_npz_units_and_pickles_rejected(tmp_path):
    cm = _procedural(5, 30.0).joints * 100  # centimetres by mistake
    np.savez(tmp_path / "cm.npz", joints=cm, fps=30)
    with pytest.raises(MotionError, match="wrong units"):
        load_npz(tmp_path / "cm.npz")
    np.savez(tmp_path / "obj.npz", joints=np.array([None, 1], dtype=object), fps=30)
    with pytest.raises(MotionError, match="cannot read NPZ"):
        load_npz(tmp_path / "obj.npz")
    with pytest.raises(MotionError, match="unknown motion format"):
        load_motion(tmp_path / "x.csv")
