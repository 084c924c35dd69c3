"""BVH import for every naming convention, units, joint maps, bad files; the shared corpora (skipped when
../shared is absent). The small BVH rigs are written by the tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.data.synthetic.body import head_frame_from_joints
from egopose_pl.data.synthetic.library import SPLITS, clip_group, expand_motion, load_clip, motion_library
from egopose_pl.data.synthetic.motion_io import MotionError, bvh_clip_info, load_bvh, stature
from egopose_pl.errors import InputError
from egopose_pl.recipes.synthetic import generate
from egopose_pl.skeleton import JOINTS

from helpers.bvh_rigs import BANDAI_CLIPS, NAMINGS, mkdir, rest_positions, write_bvh, write_corpus

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "mocap"
J = {n: i for i, n in enumerate(JOINTS)}


def joint_map_file(path: Path, naming: str = "custom", **changes) -> str:
    mapping = dict(NAMINGS[naming][0], **changes)
    path.write_text(json.dumps({k: v for k, v in mapping.items() if v is not None}))
    return str(path)


@pytest.mark.parametrize("naming", sorted(NAMINGS))
@pytest.mark.parametrize("six_channels", [False, True])
def test_every_naming_convention(tmp_path, naming, six_channels):
    path = write_bvh(tmp_path / f"{naming}.bvh", naming, scale=100.0, six_channels=six_channels)
    joint_map = joint_map_file(tmp_path / "map.json") if naming == "custom" else None
    m = load_bvh(path, units="cm", joint_map=joint_map)
    rest = rest_positions()
    want = np.stack([rest[n] for n in JOINTS])
    assert m.fps == 30.0 and m.joints.shape == (3, 16, 3)
    assert np.allclose(m.joints[0], want, atol=1e-6) and np.allclose(m.joints[2], want, atol=1e-6)
    # forward kinematics: a 90 degree knee flexion swings the ankle and toe behind the knee
    knee = m.joints[1, J["LeftLeg"]]
    assert np.allclose(m.joints[1, J["LeftFoot"]] - knee, [0, 0, -0.42], atol=1e-6)
    assert np.allclose(m.joints[1, J["LeftToeBase"]] - knee, [0, -0.13, -0.47], atol=1e-6)
    assert np.allclose(m.joints[1, J["RightFoot"]], want[J["RightFoot"]], atol=1e-6)


def test_units_given_or_detected(tmp_path, capsys):
    rest = np.stack([rest_positions()[n] for n in JOINTS])
    for unit, scale in (("m", 1.0), ("cm", 100.0), ("mm", 1000.0), ("inch", 1 / 0.0254)):
        folder = tmp_path / unit
        folder.mkdir()
        path = write_bvh(folder / "rig.bvh", scale=scale)
        assert np.allclose(load_bvh(path, units=unit).joints[0], rest, atol=1e-6)
        assert "warning" not in capsys.readouterr().err
        assert np.allclose(load_bvh(path).joints[0], rest, atol=1e-6)
        err = capsys.readouterr().err
        assert f"detected {unit!r}" in err and str(folder) in err and "rig.bvh" in err
    with pytest.raises(InputError, match="unknown units 'furlong'"):
        load_bvh(tmp_path / "m" / "rig.bvh", units="furlong")
    with pytest.raises(MotionError, match="wrong units"):  # metres read as centimetres: a 1.5 cm person
        load_bvh(tmp_path / "m" / "rig.bvh", units="cm")


@pytest.mark.parametrize("naming, dropped, source", [
    ("bandai", "LeftToeBase", "Toes_L"), ("3dsmax", "RightForeArm", "RightElbow"),
    ("mixamo", "Head", "Head"),
])
def test_missing_joint_names_the_file_and_joint(tmp_path, naming, dropped, source):
    path = write_bvh(tmp_path / "lacking.bvh", naming, drop=dropped)
    with pytest.raises(MotionError, match="match no known BVH naming") as err:
        load_bvh(path, units="m")
    assert "lacking.bvh" in str(err.value) and f"closest: {'motionbuilder' if naming == 'mixamo' else naming}" \
        in str(err.value) and source in str(err.value) and "--joint-map" in str(err.value)


def test_joint_map_errors(tmp_path):
    path = write_bvh(tmp_path / "custom.bvh", "custom")
    with pytest.raises(MotionError, match="match no known BVH naming"):
        load_bvh(path, units="m")
    absent = joint_map_file(tmp_path / "absent.json", LeftHand="wrist_l")
    with pytest.raises(MotionError, match=r"custom.bvh: joints of .*absent.json not in the file: \['wrist_l'\]"):
        load_bvh(path, units="m", joint_map=absent)
    lacking = joint_map_file(tmp_path / "lacking.json", Head=None)
    with pytest.raises(InputError, match=r"lacking.json: .*missing \['Head'\]"):
        load_bvh(path, units="m", joint_map=lacking)
    bad = joint_map_file(tmp_path / "bad.json", Head=3)
    with pytest.raises(InputError, match="bad.json: joint map key 'Head'"):
        load_bvh(path, units="m", joint_map=bad)
    # a midpoint: Neck between the two shoulders
    mid = joint_map_file(tmp_path / "mid.json", Neck=[f"jnt_{J['LeftArm']}", f"jnt_{J['RightArm']}"])
    m = load_bvh(path, units="m", joint_map=mid)
    assert np.allclose(m.joints[0, J["Neck"]], rest_positions()["Neck"] + [0, -0.03, 0], atol=1e-6)


def test_bad_motion_blocks(tmp_path):
    good = write_bvh(tmp_path / "good.bvh").read_text()
    rows = good.split("Frame Time: 0.0333333\n")[1].strip().split("\n")
    truncated = write_bvh(tmp_path / "truncated.bvh", motion_text="\n".join(rows[:2] + [rows[2][:40]]))
    with pytest.raises(MotionError, match=r"truncated.bvh: truncated or overlong MOTION: \d+ values, expected 3 "
                                          r"frames x 57 channels"):
        load_bvh(truncated, units="m")
    values = rows[2].split()
    values[10] = "12.5abc"
    text = write_bvh(tmp_path / "text.bvh", motion_text="\n".join(rows[:2] + [" ".join(values)]))
    with pytest.raises(MotionError, match=r"text.bvh: non-numeric value '12.5abc' at frame 2, channel "
                                          r"Neck Xrotation"):
        load_bvh(text, units="m")
    (tmp_path / "channel.bvh").write_text(good.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", 1))
    with pytest.raises(MotionError, match="channel.bvh: joint Spine: unknown channel 'Wrotation'"):
        load_bvh(tmp_path / "channel.bvh", units="m")


def test_clip_info_from_corpus_names():
    assert bvh_clip_info("x/dataset-1_walk-back_not-confident_001.bvh") == (
        "walk-back", "dataset-1_walk-back_not-confident_001")
    assert bvh_clip_info("cmu/131_03.bvh") == (None, "cmu_subject_131")
    assert bvh_clip_info("mine/take7.bvh") == (None, "take7")


def _corpus(name: str) -> list[Path]:
    files = sorted((SHARED / name).rglob("*.bvh"))
    if not files:
        pytest.skip(f"{SHARED / name} not available")
    return files


def test_bandai_corpus_imports_with_left_on_the_left():
    files = _corpus("bandai1")
    assert len(files) == 174
    heights, actions = [], set()
    for path in files:
        m = load_bvh(path, units="cm")
        j = m.joints
        heights.append(stature(j))
        actions.add(m.action)
        assert m.fps == 30.0 and m.name == path.stem
        # Y up: the head above the ankles; the left side on the body's left: walking goes forward in the
        # hip frame (left = RightUpLeg -> LeftUpLeg, forward = left x up)
        assert np.median(j[:, J["Head"], 1] - j[:, J["LeftFoot"], 1]) > 1.0
        assert np.allclose(np.linalg.det(head_frame_from_joints(j)), 1.0, atol=1e-6)
        if m.action == "walk":
            forward = np.cross(j[:, J["LeftUpLeg"]] - j[:, J["RightUpLeg"]], [0.0, 1.0, 0.0])
            velocity = np.diff(j[:, J["Neck"]], axis=0)
            assert np.mean((velocity * forward[1:]).sum(-1) > 0) > 0.95, path.name
    assert 1.2 < min(heights) and max(heights) < 1.4
    assert actions == {"walk", "run", "dash", "walk-back", "walk-left", "walk-right", "bow", "bye", "guide",
                       "byebye", "respond", "call", "punch", "kick", "slash", "dance-short"}


def test_cmu_and_bandai_units_detected():
    for corpus, unit in (("cmu", "cmu"), ("bandai1", "cm")):
        for path in _corpus(corpus)[:4]:
            assert np.array_equal(load_bvh(path).joints, load_bvh(path, units=unit).joints), path.name


def test_expand_motion_dirs_globs_files(tmp_path):
    root = write_corpus(tmp_path / "corpus")
    found = dict(expand_motion([str(root)]))
    assert len(found) == 9 + 5 + 1 and not any(found.values())  # recursive, .bvh / .npz only, all found
    globbed = dict(expand_motion([str(root / "bandai" / "**" / "*_walk_*.bvh"), str(root / "mine.npz")]))
    assert sorted(Path(p).stem for p in globbed) == ["dataset-1_walk_normal_001", "dataset-1_walk_old_001",
                                                      "dataset-1_walk_sad_001", "mine"]
    assert globbed[str((root / "mine.npz").resolve())] is True
    with pytest.raises(MotionError, match="nothing-here.*no .bvh / .npz"):
        expand_motion([str(tmp_path / "nothing-here" / "*.bvh")])


def test_library_splits_by_clip_and_subject(tmp_path, capsys):
    root = write_corpus(tmp_path / "corpus")
    lib = motion_library([str(root)], units=None)
    assert list(lib.skipped) == [str((root / "cmu" / "broken.bvh").resolve())]
    assert "truncated" in lib.skipped[str((root / "cmu" / "broken.bvh").resolve())]
    clips = {s: [Path(p).stem for p in lib.clips[s]] for s in SPLITS}
    every = [c for s in SPLITS for c in clips[s]]
    assert sorted(every) == sorted(BANDAI_CLIPS + ["05_01", "05_02", "05_03", "07_01", "mine"])  # once each
    assert all(clips[s] for s in SPLITS) and not lib.shared
    # 12 groups (9 Bandai clips, CMU subjects 05 and 07, the NPZ): 8 / 2 / 2
    assert [len({clip_group(p, load_clip(p)) for p in lib.clips[s]}) for s in SPLITS] == [8, 2, 2]
    home = {s for s in SPLITS for c in clips[s] if c.startswith("05_")}
    assert len(home) == 1  # a CMU subject's trials never straddle splits
    # the split is a property of the clips, not of the order they are given in or of other runs
    again = motion_library([str(root / "mine.npz"), str(root / "cmu"), str(root / "bandai")])
    assert again.clips == lib.clips
    # a broken file named directly is an error, not a skip
    with pytest.raises(MotionError, match="broken.bvh: truncated"):
        motion_library([str(root / "cmu" / "broken.bvh"), str(root / "bandai")])
    # fewer than 3 groups: shared, with a warning
    capsys.readouterr()
    shared = motion_library([str(root / "cmu" / "05_01.bvh"), str(root / "mine.npz")])
    assert shared.shared and shared.clips["train"] == shared.clips["test"]
    assert "fewer than the 3 splits" in capsys.readouterr().err


def test_generate_draws_each_split_from_its_clips(tmp_path):
    root = write_corpus(tmp_path / "corpus")
    out = tmp_path / "out"
    generate(out, subjects=6, frames_per_subject=12, seed=0, pose_only=True, motion=[str(root)], units="cm")
    summary = json.loads((out / "summary.json").read_text())
    listed = summary["motion"]["clips"]
    assert set(listed) == set(SPLITS) and summary["motion"]["shared_across_splits"] is False
    # units="cm" reads the CMU-unit rigs as centimetres: a 27 cm person, skipped and counted like the broken file
    skipped = {Path(p).stem: reason for p, reason in summary["motion"]["skipped"].items()}
    assert sorted(skipped) == ["05_01", "05_02", "05_03", "07_01", "broken"]
    assert "is not an adult's" in skipped["05_01"] and "truncated" in skipped["broken"]
    assert sorted(c for s in SPLITS for c in listed[s]) == sorted(BANDAI_CLIPS + ["mine"])
    samples = [decode(raw, decode_images=False) for shard in expand_paths([str(out)])
               for raw in iter_raw_samples(shard)]
    assert len(samples) == 6 * 12 and {s.meta["split"] for s in samples} == set(SPLITS)
    for s in samples:
        assert s.meta["motion"] in listed[s.meta["split"]], (s.meta["motion"], s.meta["split"])
        if "_walk_" in s.meta["motion"]:
            assert s.meta["action"] == "walk" and s.meta["action_category"] == 8
        elif "_run_" in s.meta["motion"]:
            assert s.meta["action"] == "run" and s.meta["action_category"] is None


def test_shared_corpora_as_libraries():
    bandai = _corpus("bandai1")[0].parent
    lib = motion_library([str(bandai)], units="cm")
    assert lib.skipped == {} and not lib.shared
    sizes = [len(lib.clips[s]) for s in SPLITS]
    assert sum(sizes) == 174 and sizes == [122, 26, 26]
    assert len({p for s in SPLITS for p in lib.clips[s]}) == 174  # no clip in two splits
    # CMU: subjects 01 and 131 are two groups, fewer than the splits: shared
    cmu = motion_library([str(_corpus("cmu")[0].parent)])
    assert cmu.shared and len(cmu.clips["test"]) == 4


# -- sanity ---------------------------------------------------------------------------------------------
def _rest_clip(frames: int = 10) -> np.ndarray:
    """(frames, 16, 3) the RIG standing still, metres."""
    return np.repeat(np.stack([rest_positions()[n] for n in JOINTS])[None], frames, 0)


def _stretched(j):
    j[5:, J["LeftFoot"], 1] -= 0.05  # the shin grows by 5 cm halfway through
    return j


def _jumping(j):
    j[3:] += [0, 0.6, 0]  # in the air for 7 of 10 frames
    return j


def _upside_down(j):
    j[..., 1] *= -1
    return j


@pytest.mark.parametrize("change, message", [
    (_stretched, "bone to LeftFoot changes length by 11 %"),
    (_jumping, "feet are off the floor"),
    (_upside_down, "head is below the feet"),
    (lambda j: j * 0.6, "head-to-ankle length 0.91 m is not an adult's"),
    (lambda j: j, None),
])
def test_sanity_checks_name_the_file(tmp_path, change, message):
    path = tmp_path / "clip.npz"
    np.savez(path, joints=change(_rest_clip()), fps=30.0)
    if message is None:
        assert load_clip(str(path)).joints.shape == (10, 16, 3)
        return
    with pytest.raises(MotionError, match=message) as err:
        load_clip(str(path))
    assert "clip.npz" in str(err.value)


def test_stretching_bvh_bone_is_a_counted_skip(tmp_path):
    """Position channels that move a joint away from its parent (a stretching bone) in a library."""
    write_bvh(mkdir(tmp_path / "lib") / "a.bvh", frames=6)
    write_bvh(tmp_path / "lib" / "b.bvh", frames=6)
    path = write_bvh(tmp_path / "lib" / "c.bvh", six_channels=True, frames=6)
    rows = path.read_text().split("Frame Time: 0.0333333\n")
    lines = rows[1].strip().split("\n")
    # the LeftLeg then LeftFoot channels (x y z position, 3 rotations); the shin shortens from frame 3 on
    legs = "0 -0.42 0 0 0 0 0 -0.42 0 0 0 0"
    assert all(legs in ln for ln in lines)
    lines = [ln.replace(legs, legs[:16] + "0 -0.3 0 0 0 0", 1) if k >= 3 else ln for k, ln in enumerate(lines)]
    path.write_text(rows[0] + "Frame Time: 0.0333333\n" + "\n".join(lines) + "\n")
    lib = motion_library([str(tmp_path / "lib")], units="m")
    assert [Path(p).name for p in lib.skipped] == ["c.bvh"]
    assert "bone to LeftFoot changes length" in next(iter(lib.skipped.values()))
