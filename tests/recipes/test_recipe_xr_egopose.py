"""xR-EgoPose recipe on a faithful miniature of the released layout built in tmp_path."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from egopose_pl.actions import action_category
from egopose_pl.camera import (
    XR_EGOPOSE_RAW,
    centered_crop_box,
    transform_points,
    xr_egopose_camera,
    xr_egopose_world_to_camera,
)
from egopose_pl.data.check import check_shards
from egopose_pl.recipes.xr_egopose import main
from egopose_pl.skeleton import HEATMAP_JOINTS, JOINTS

from helpers.shards import read_all

# ~65 Mixamo bones as in the release (fingers, eyes, end sites): every one carries data
MIXAMO_BONES = (["Hips", "Spine", "Spine1", "Spine2", "Neck", "Head", "HeadTop_End", "LeftEye", "RightEye"]
                + [f"{s}{b}" for s in ("Left", "Right") for b in ("Shoulder", "Arm", "ForeArm", "Hand")]
                + [f"{s}Hand{f}{i}" for s in ("Left", "Right") for f in ("Thumb", "Index", "Middle", "Ring")
                   for i in range(1, 5)]
                + [f"{s}{b}" for s in ("Left", "Right") for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Toe_End")])
# (set, character, env, clip) -- real character names from the official split lists
SEQUENCES = [
    ("TrainSet", "female_003_a_a", "env_001", "Boxing"),
    ("TrainSet", "female_003_a_a", "env_002", "Shaking_Hands_2_mixamo_com"),
    ("TrainSet", "male_008_f_s", "env_001", "walking"),
    ("TestSet", "male_001_a_a", "env_001", "Talking"),
    ("TestSet", "male_001_a_a", "env_002", "Some_Unknown_Clip"),
    ("ValSet", "male_008_a_a", "env_001", "Patting"),
]
FRAMES = (1, 2, 3)
SPLIT = {"TrainSet": "train", "TestSet": "test", "ValSet": "val"}
DEFECTS = {  # (character, env, frame) -> defect; 2D defects both in a training and a scored (val / test) frame
    ("female_003_a_a", "env_001", 2): "missing_json",
    ("female_003_a_a", "env_001", 3): "hand_far_outside",
    ("female_003_a_a", "env_002", 3): "missing_png",
    ("male_008_f_s", "env_001", 1): "null_pts2d",
    ("male_001_a_a", "env_001", 3): "no_pts3d",
    ("male_001_a_a", "env_002", 1): "no_char_height",
    ("male_001_a_a", "env_002", 2): "hand_off",
    ("male_001_a_a", "env_002", 3): "null_pts2d",
    ("male_008_a_a", "env_001", 2): "hand_far_outside",
    ("male_008_a_a", "env_001", 3): "no_labels",
}
# 2D defects a val / test frame survives: the joint it makes unlabelled (None: 2D from the 3D)
SCORED_KEEPS = {"hand_far_outside": "LeftHand", "hand_off": "RightHand", "null_pts2d": None}
EXPECTED_SKIPS = {
    "unpaired png (no json with its frame id)": 1,
    "unpaired json (no png with its frame id)": 1,
    "missing or null pts2d_fisheye": 1,
    "missing or null pts3d_fisheye": 2,
    "2D label far outside the image": 1,
}
EXPECTED_COUNTED = {
    "frames_2d_from_3d": {"missing or null pts2d_fisheye": 1},
    "joints_unlabelled": {"2D label far outside the image": 1, "2D label disagrees with the projected 3D": 1},
}


def _camera_frame_pose(rng) -> np.ndarray:
    """(65, 3) cm camera-frame points: body joints 10-75 deg off-axis (some leave the 800 crop), Head behind."""
    n = len(MIXAMO_BONES)
    theta = np.radians(rng.uniform(10, 75, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    dist = rng.uniform(30, 160, n)
    pts = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1) * dist[:, None]
    pts[MIXAMO_BONES.index("Head")] = [0.0, -12.0, -5.0]  # above and behind the lens: outside the view
    t = np.radians(80)  # left foot 80 deg off-axis on the left: inside 1280x800, left of the 800 crop
    pts[MIXAMO_BONES.index("LeftFoot")] = [-100 * np.sin(t), 0.0, 100 * np.cos(t)]
    return pts


def _image(rng) -> np.ndarray:
    """1280x800 RGBA, smooth content (JPEG-friendly) that differs per frame."""
    yy, xx = np.mgrid[0:800, 0:1280].astype(np.float32)
    a, b = rng.uniform(0.05, 0.2, 2)
    base = 127 + 100 * np.sin(xx * a / 10 + yy * b / 10)
    img = np.stack([base, np.roll(base, 37, 1), 255 - base, np.full_like(base, 255)], -1)
    return img.clip(0, 255).astype(np.uint8)


def build_fixture(root: Path) -> dict:
    """Writes the miniature; returns {key: dict(expected fields)} for the frames that must be written."""
    rng = np.random.default_rng(0)
    expected = {}
    for set_name, char, env, clip in SEQUENCES:
        cam_dir = root / set_name / char / env / "cam_down"
        for sub in ("rgba", "json", "depth", "objectId"):
            (cam_dir / sub).mkdir(parents=True, exist_ok=True)
        cam_block = {"cam_fov": 190.0, "trans": rng.uniform(-50, 50, 3).tolist(),
                     "rot": rng.uniform(-20, 20, 3).tolist()}
        cam_to_world = np.linalg.inv(xr_egopose_world_to_camera(cam_block["trans"], cam_block["rot"]))
        for frame in FRAMES:
            defect = DEFECTS.get((char, env, frame))
            pts3d = _camera_frame_pose(rng)
            if defect == "hand_off":
                pts3d[MIXAMO_BONES.index("RightHand")] = [20.0, 30.0, 60.0]  # 31 deg off-axis: in the image
            pts2d = XR_EGOPOSE_RAW.project(pts3d / 100.0)  # the dataset 2D: 3D through the dataset lens
            if defect == "hand_far_outside":
                pts2d[MIXAMO_BONES.index("LeftHand")] = [4200.0, -2600.0]
            if defect == "hand_off":  # in the image, 40 px from the projected 3D
                pts2d[MIXAMO_BONES.index("RightHand")] += [40.0, 0.0]
            world = transform_points(cam_to_world, pts3d)
            order = rng.permutation(len(MIXAMO_BONES))  # the raw list is not in hierarchy order
            d = {
                "action": clip,
                "camera": cam_block,
                "char_height": 170.5,
                "joints": [{"name": "mixamorig:" + MIXAMO_BONES[i], "rot": rng.uniform(-180, 180, 3).tolist(),
                            "trans": world[i].tolist()} for i in order],
                "pts2d_fisheye": pts2d[order].T.tolist(),
                "pts3d_fisheye": pts3d[order].T.tolist(),
            }
            if defect in ("null_pts2d", "no_labels"):
                d["pts2d_fisheye"] = None
            if defect in ("no_pts3d", "no_labels"):
                del d["pts3d_fisheye"]
            if defect == "no_char_height":
                del d["char_height"]
            image = _image(rng)
            if defect != "missing_json":
                (cam_dir / "json" / f"{char}_{frame:06d}.json").write_text(json.dumps(d))
            if defect != "missing_png":
                cv2.imwrite(str(cam_dir / "rgba" / f"{char}.rgba.{frame:06d}.png"), image,
                            [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if defect in (None, "no_char_height") or (set_name != "TrainSet" and defect in SCORED_KEEPS):
                where = {MIXAMO_BONES[i]: i for i in range(len(MIXAMO_BONES))}
                expected[f"{char}_{env}_{frame:06d}"] = dict(
                    split=SPLIT[set_name], subject=char, sequence=env, frame=frame,
                    action=clip.replace("_mixamo_com", ""), category=action_category(clip),
                    pose3d=pts3d[[where[n] for n in JOINTS]] / 100.0,
                    kp2d_raw=pts2d[[where[n] for n in HEATMAP_JOINTS]],
                    char_height=None if defect == "no_char_height" else 170.5, image=image[..., :3][..., ::-1],
                    unlabelled=[HEATMAP_JOINTS.index(n) for n in [SCORED_KEEPS.get(defect)] if n])
    # a stray file the recipe must ignore, and the rot/ symlink folder of the release
    (root / "TrainSet" / "female_003_a_a" / "env_001" / "cam_down" / "json" / "notes.txt").write_text("x")
    return expected


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("xr")
    return root, build_fixture(root)


def test_every_sample_matches_the_fixture(dataset, tmp_path, capsys):
    root, expected = dataset
    out = tmp_path / "shards"
    assert main(["--root", str(root), "--out", str(out), "--workers", "2", "--chunk-size", "2"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 12 samples" in printed and "joints_unlabelled 1: 2D label far outside the image" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == EXPECTED_SKIPS
    assert summary["counted"] == EXPECTED_COUNTED
    assert summary["written"] == {"train": 5, "test": 5, "val": 2}
    assert all(any(part in e for part in (".json", ".png")) for e in summary["skipped_examples"])
    # the far-outside hand skips the training frame (val keeps its frame with that joint unlabelled)
    assert any("female_003_a_a_000003.json: LeftHand" in e for e in summary["skipped_examples"])
    report = check_shards([str(out)], progress=False)
    assert report.errors == [] and report.samples == 12
    assert report.by_category == {"Gaming": 1, "Greeting": 2, "Walking": 2, "Talking": 2, "none": 3, "Patting": 2}
    samples = read_all(out)
    assert set(samples) == set(expected)
    stored_cam = xr_egopose_camera(800, 368)
    x0, y0 = centered_crop_box(XR_EGOPOSE_RAW, 800)
    assert (x0, y0) == (255, 0)
    for key, exp in expected.items():
        s = samples[key]
        m = s.meta
        assert (m["source"], m["split"], m["subject"], m["sequence"], m["frame"]) == \
            ("xr_egopose", exp["split"], exp["subject"], exp["sequence"], exp["frame"])
        assert m["action"] == exp["action"] and m["action_category"] == exp["category"]
        assert m["char_height"] == exp["char_height"]
        assert m["camera"] == stored_cam.to_dict()
        np.testing.assert_allclose(s.pose3d, exp["pose3d"], atol=1e-6)
        assert s.pose3d_mask is None  # all 16 joints known
        # 2D: the dataset label through crop + resize (2 inside, 1 outside the crop, 0 and (0, 0) where
        # unlabelled); equals the stored camera's projection of the 3D
        scale = 368 / 800
        want = (exp["kp2d_raw"] - [x0, y0] + 0.5) * scale - 0.5
        inside = (want >= -0.5).all(1) & (want < 367.5).all(1)
        vis = np.where(inside, 2, 1)
        vis[exp["unlabelled"]] = 0
        np.testing.assert_array_equal(s.kp2d[:, 2], vis)
        labelled = vis > 0
        np.testing.assert_allclose(s.kp2d[labelled, :2], want[labelled], atol=1e-3)
        assert (s.kp2d[~labelled, :2] == 0).all()
        proj = s.camera.project(s.pose3d.astype(np.float64))[[JOINTS.index(n) for n in HEATMAP_JOINTS]]
        np.testing.assert_allclose(s.kp2d[labelled, :2], proj[labelled], atol=0.01)
        # the left foot is in the 1280x800 frame but left of the crop: labelled, outside the stored image
        foot = s.kp2d[HEATMAP_JOINTS.index("LeftFoot")]
        assert foot[2] == 1 and foot[0] < -0.5
        crop = cv2.resize(np.ascontiguousarray(exp["image"][y0:y0 + 800, x0:x0 + 800]), (368, 368),
                          interpolation=cv2.INTER_AREA)
        assert s.image.shape == (368, 368, 3)
        assert np.abs(s.image.astype(int) - crop).mean() < 3
    assert samples["male_008_a_a_env_001_000002"].kp2d[HEATMAP_JOINTS.index("LeftHand"), 2] == 0  # val, far outside
    assert samples["male_001_a_a_env_002_000002"].kp2d[HEATMAP_JOINTS.index("RightHand"), 2] == 0  # test, off by 40 px
    assert (samples["male_001_a_a_env_002_000003"].kp2d[:, 2] > 0).all()  # test, null 2D: projected from the 3D
    # the Head sits behind the lens: its 3D is stored even though it has no 2D label
    assert all(s.pose3d[1, 2] < 0 for s in samples.values())


def test_resume_keeps_finished_chunks(dataset, tmp_path, capsys):
    root, _ = dataset
    out = tmp_path / "shards"
    args = ["--root", str(root), "--out", str(out), "--chunk-size", "2", "--sets", "TrainSet", "ValSet"]
    assert main(args) == 0
    first = json.loads((out / "summary.json").read_text())
    before = {k: (s.kp2d.tobytes(), s.meta) for k, s in read_all(out).items()}
    markers = sorted((out / ".done").glob("*.json"))
    victim = markers[1]
    for shard in json.loads(victim.read_text())["shards"]:
        (out / shard).unlink()
    victim.unlink()
    assert main(args) == 0
    second = json.loads((out / "summary.json").read_text())
    assert second["resumed_chunks"] == len(markers) - 1
    assert (second["written"], second["skipped"], second["counted"]) == \
        (first["written"], first["skipped"], first["counted"])
    assert first["counted"] == {"joints_unlabelled": {"2D label far outside the image": 1}}
    after = {k: (s.kp2d.tobytes(), s.meta) for k, s in read_all(out).items()}
    assert after == before
    capsys.readouterr()
    assert main(args + ["--size", "256"]) == 2  # no mixing of two settings
    assert re.fullmatch(r"xr_egopose\.py: error: .*recipe\.json: .*other options.*size.*\n", capsys.readouterr().err)


def test_errors_name_the_folder(dataset, tmp_path, capsys):
    root, _ = dataset
    assert main(["--root", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert re.fullmatch(r"xr_egopose\.py: error: .*TrainSet: set folder not found\n", capsys.readouterr().err)
    wrong = tmp_path / "TestSet" / "female_003_a_a" / "env_001"
    wrong.mkdir(parents=True)
    assert main(["--root", str(tmp_path), "--out", str(tmp_path / "o"), "--sets", "TestSet"]) == 2
    assert re.fullmatch(r"xr_egopose\.py: error: .*female_003_a_a.*official train split.*\n", capsys.readouterr().err)


def test_corrupt_or_wrong_size_image_is_a_counted_skip(dataset, tmp_path):
    root, _ = dataset
    src = root / "ValSet" / "male_008_a_a" / "env_001" / "cam_down"
    dst = tmp_path / "r" / "ValSet" / "male_008_a_a" / "env_001" / "cam_down"
    for sub in ("json", "rgba"):
        (dst / sub).mkdir(parents=True)
    for frame in (1, 2):
        name = f"male_008_a_a_{frame:06d}.json"
        (dst / "json" / name).write_text((src / "json" / name).read_text())
    (dst / "rgba" / "male_008_a_a.rgba.000001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    cv2.imwrite(str(dst / "rgba" / "male_008_a_a.rgba.000002.png"), np.zeros((400, 640, 4), np.uint8))
    out = tmp_path / "o"
    assert main(["--root", str(tmp_path / "r"), "--out", str(out), "--sets", "ValSet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"val": 0}
    assert summary["skipped"] == {"unreadable image": 1, "unexpected image size": 1}
    assert summary["counted"] == {}  # frame 2's unlabelled hand is not counted: the frame was skipped
    assert any("male_008_a_a.rgba.000001.png" in e for e in summary["skipped_examples"])
