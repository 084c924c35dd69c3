"""UnrealEgo / UnrealEgo2 recipe on miniatures of both released layouts (split files, per-frame json, stereo PNGs),
with planted defects; every written sample checked against what was planted."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from egopose_pl.data.check import check_shards
from egopose_pl.recipes import unrealego
from egopose_pl.skeleton import HEATMAP_JOINTS, JOINTS, UNREALEGO_JOINTS, UNREALEGO_MAP

from helpers.ocam_calibrations import UNREALEGO, ocam
from helpers.shards import read_all

LENS = ocam(UNREALEGO)
STORED = LENS.resize(256, 256)
OTHER_JOINTS = ("spine_01", "clavicle_l", "index_01_l")  # more of the 72 the json holds, not read
GLASSES = "SKM_MenReadingGlasses_Shape_01"
# (split file, environment, human, category, motion, frames); a frame's defect by (motion, frame)
SEQUENCES = [("train", "Lab_Scene", "rp_eric_rigged_001_ue4", "026", "Chip", 4),
             ("train", "KyotoAlley", "rp_manuel_rigged_001_ue4", "023", "Dancing", 2),
             ("validation", "Lab_Scene", "rp_eric_rigged_001_ue4", "001", "Jump", 2),
             ("test", "ArchVis", "rp_adanna_rigged_003_ue4", "017", "Opening", 3)]
DEFECTS = {("Chip", 1): "missing_image", ("Chip", 2): "missing_joint", ("Dancing", 1): "nan_pose",
           ("Opening", 0): "off_rig", ("Opening", 2): "no_json", ("Jump", 1): "one_2d_off"}  # the last one is kept
SPLIT = {"train": "train", "validation": "val", "test": "test"}
OURS_OF = {theirs: ours for ours, theirs in UNREALEGO_MAP.items()}


def rig(version: int) -> dict[str, np.ndarray]:
    """(4, 4) camera -> device per view, metres: 12 cm apart, parallel, the device at their midpoint (UnrealEgo: the
    device's 3D is the mean of theirs); in UnrealEgo2, whose json gives the device's 3D, the right camera also turned
    4 degrees and both 1 cm below the device origin."""
    out = {}
    for view, x, yaw in (("left", -0.06, 0.0), ("right", 0.06, np.radians(4.0) if version == 2 else 0.0)):
        m = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        m[:3, 3] = [x, 0.01 if version == 2 else 0.0, 0.0]
        out[view] = m
    return out


def device_pose(rng) -> np.ndarray:
    """(17 + extras, 3) metres in the device frame: joints 10-70 degrees off its axis, 0.3-1.4 m away."""
    n = len(UNREALEGO_JOINTS) + 1 + len(OTHER_JOINTS)
    theta, phi, dist = np.radians(rng.uniform(10, 70, n)), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.3, 1.4, n)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1) * dist[:, None]


def write_png(path, rng) -> np.ndarray:
    """A smooth 1024x1024 frame as PNG; returns it RGB."""
    yy, xx = np.mgrid[0:1024, 0:1024].astype(np.float32)
    a, b = rng.uniform(0.05, 0.2, 2)
    base = 127 + 100 * np.sin(xx * a / 10 + yy * b / 10)
    bgr = np.stack([base, np.roll(base, 37, 1), 255 - base], -1).clip(0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), bgr)
    return bgr[..., ::-1]


def build(root, version: int, seed: int):
    """The miniature under root (UnrealEgo2: images under root/rgb, json under root/pose); returns (image root,
    pose root, {key: planted}) for the frames the recipe must write."""
    rng = np.random.default_rng(seed)
    rgb, pose_root = (root / "rgb", root / "pose") if version == 2 else (root, root)
    rgb.mkdir(parents=True, exist_ok=True)
    names = UNREALEGO_JOINTS + ("pelvis",) + OTHER_JOINTS
    rigs, expected, lines = rig(version), {}, {s: [] for s in SPLIT}
    for split, env, human, cat, motion, n in SEQUENCES:
        parts = (env, "Day", human, GLASSES, cat, motion)
        lines[split].append("/CT/UnrealEgo/static00/UnrealEgoData/" + "/".join(parts))  # the authors' paths
        for f in range(n):
            defect = DEFECTS.get((motion, f))
            device = device_pose(rng)
            cams = {v: (device - m[:3, 3]) @ m[:3, :3] for v, m in rigs.items()}  # R^T (p - t), metres
            if defect == "off_rig":
                cams["right"] = cams["right"] * 1.05
            joints = {}
            for j, name in enumerate(names):
                entry = {"trans": rng.normal(0, 100, 3).tolist(), "rot": rng.normal(0, 90, 3).tolist()}
                for v in rigs:
                    entry[f"camera_{v}_pts3d"] = (cams[v][j] * 100).tolist()  # cm
                    entry[f"camera_{v}_pts2d"] = (LENS.project(cams[v][j]) + rng.normal(0, 0.3, 2)).tolist()
                if version == 2:
                    entry["device_pts3d"] = (device[j] * 100).tolist()
                joints[name] = entry
            pts2d = {v: np.array([joints[nm][f"camera_{v}_pts2d"] for nm in names]) for v in rigs}
            if defect == "one_2d_off":
                joints["hand_l"]["camera_left_pts2d"][0] += 40.0  # counted; kp2d comes from the 3D
            if defect == "missing_joint":
                del joints["calf_l"]
            if defect == "nan_pose":
                joints["hand_r"]["camera_left_pts3d"][1] = float("nan")
            frame = {"ground_z_value": 0.0, "joints": joints,
                     "camera_left": {"trans": [0, -6, 160], "rot": [0, -30, 0]},
                     "camera_right": {"trans": [0, 6, 160], "rot": [0, -30, 0]}}
            if defect != "no_json":
                path = pose_root.joinpath(*parts, "json", f"frame_{f}.json")
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(frame))  # NaN as JSON's NaN literal, as Python writes it
            images = {}
            for v in rigs:
                if not (defect == "missing_image" and v == "right"):
                    images[v] = write_png(rgb.joinpath(*parts, "fisheye_final_image", f"camera_{v}", f"final_{f}.png"),
                                          rng)
            if defect in (None, "one_2d_off"):
                key = "_".join(parts + (str(f),))
                expected[key] = {"split": SPLIT[split], "parts": parts, "frame": f, "device": device,
                                 "cams": cams, "rigs": rigs, "images": images, "pts2d": pts2d}
    for split, rows in lines.items():
        (rgb / f"{split}.txt").write_text("\n".join(rows) + "\n")
    return rgb, pose_root, expected


@pytest.fixture(scope="module", params=[1, 2], ids=["unrealego", "unrealego2"])
def mini(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"ue{request.param}")
    calib = root / "fisheye_calibration_UEP.json"
    calib.write_text(json.dumps(UNREALEGO))
    return (request.param, calib, *build(root / "data", request.param, request.param))


def run(mini, out, *extra):
    version, calib, rgb, pose_root, _ = mini
    args = ["--root", str(rgb), "--calibration", str(calib), "--out", str(out), "--chunk-size", "2", *extra]
    return unrealego.main(args + (["--pose-root", str(pose_root)] if version == 2 else []))


def ours(values: np.ndarray) -> np.ndarray:
    """(>= 16, 3) planted values in the json's joint order -> (16, 3) ours, by name."""
    return np.stack([values[UNREALEGO_JOINTS.index(UNREALEGO_MAP[n])] for n in JOINTS])


def test_every_sample_matches_the_miniature(mini, tmp_path):
    version, *_, expected = mini
    out = tmp_path / "shards"
    assert run(mini, out) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 3, "val": 2, "test": 1}
    assert summary["skipped"] == {"missing image": 1, "missing or malformed joint": 2, "views off one rigid rig": 1,
                                  "missing json": 1}
    examples = "\n".join(summary["skipped_examples"])
    assert re.search(r"Chip/fisheye_final_image/camera_right/final_1\.png", examples)
    assert re.search(r"Chip/json/frame_2\.json: joint 'calf_l' missing", examples)
    assert re.search(r"Dancing/json/frame_1\.json: joint 'hand_r' 'camera_left_pts3d' is not 3 finite", examples)
    assert re.search(r"Opening/json/frame_0\.json: camera_(left|right)_pts3d .* mm off the rigid fit", examples)
    assert re.search(r"Opening/json/frame_2\.json", examples)
    assert summary["counted"] == {"joints_2d_off": {"left: over 20 px from the calibrated lens": 1}}
    samples = read_all(out)
    assert set(samples) == set(expected)
    yy, xx = np.mgrid[0:1024, 0:1024]
    circle = (np.hypot(xx - LENS.cx, yy - LENS.cy) <= 512)[..., None]
    for key, want in expected.items():
        s = samples[key]
        m = s.meta
        assert (m["source"], m["split"], m["frame"], m["sequence"]) == ("unrealego", want["split"], want["frame"],
                                                                        "/".join(want["parts"]))
        assert (m["subject"], m["category"], m["motion"], m["action_category"]) == \
            (want["parts"][2], want["parts"][4], want["parts"][5], None)
        assert m["action"] == {"026": "soccer", "023": "dancing", "001": "jumping", "017":
                               "standing_with_upper_body_movement"}[want["parts"][4]]
        assert m["device_from"] == ("device_pts3d" if version == 2 else "camera_mean") and m["kp2d_from_3d"]
        # 3D: the device frame, our joints by name, metres; the pelvis kept
        np.testing.assert_allclose(s.pose3d, ours(want["device"]), atol=1e-6)
        np.testing.assert_allclose(s.pelvis3d, want["device"][len(UNREALEGO_JOINTS)], atol=1e-6)
        assert s.pose3d_mask is None and s.kp2d is None and list(s.views) == ["left", "right"]
        for v in ("left", "right"):
            assert s.cameras[v] == STORED
            np.testing.assert_allclose(s.extrinsics[v], want["rigs"][v], atol=1e-9)
            # 2D: the view's 3D (from the device-frame 3D and its extrinsics) through its lens; the planted 2D
            ext = s.extrinsics[v]
            in_cam = (s.pose3d.astype(np.float64) - ext[:3, 3]) @ ext[:3, :3]
            heat = [JOINTS.index(n) for n in HEATMAP_JOINTS]
            np.testing.assert_allclose(s.views[v].kp2d[:, :2], STORED.project(in_cam[heat]), atol=2e-3)
            np.testing.assert_allclose(s.views[v].kp2d[:, :2], STORED.project(ours(want["cams"][v])[heat]), atol=1e-3)
            planted_2d = (ours(want["pts2d"][v])[heat] + 0.5) * 256 / 1024 - 0.5
            assert np.abs(s.views[v].kp2d[:, :2] - planted_2d).max() < 0.5  # the dataset's 2D, within its noise
            raw_uv = LENS.project(in_cam[heat])
            seen = STORED.in_image(s.views[v].kp2d[:, :2]) & (np.hypot(*(raw_uv - [LENS.cx, LENS.cy]).T) <= 512)
            assert s.views[v].kp2d[:, 2].tolist() == np.where(seen, 2.0, 1.0).tolist()
            masked = np.where(circle, want["images"][v], 0).astype(np.uint8)
            image = cv2.resize(masked, (256, 256), interpolation=cv2.INTER_AREA)
            assert np.abs(s.views[v].image.astype(int) - image).mean() < 3  # each view its own image
        assert m["image_files"]["right"] == "/".join(want["parts"]) + f"/fisheye_final_image/camera_right/" \
                                                                      f"final_{want['frame']}.png"
    report = check_shards([str(out)], progress=False)
    assert report.errors == [] and report.samples == len(expected)


def test_splits_and_resume(mini, tmp_path):
    out = tmp_path / "o"
    assert run(mini, out, "--splits", "validation") == 0
    assert json.loads((out / "summary.json").read_text())["written"] == {"val": 2}
    assert run(mini, out, "--splits", "validation") == 0
    assert json.loads((out / "summary.json").read_text())["resumed_chunks"] == 1


def test_bad_inputs_are_named(mini, tmp_path, capsys):
    version, calib, rgb, pose_root, _ = mini
    bad = tmp_path / "bad_calibration.json"
    bad.write_text(json.dumps({k: v for k, v in UNREALEGO.items() if k != "polynomialW2C"}))
    assert run((version, bad, rgb, pose_root, None), tmp_path / "o1") == 2
    assert re.search(r"bad_calibration\.json: calibration lacks key 'polynomialW2C'", capsys.readouterr().err)
    # another lens (the W2C polynomial scaled): the dataset's 2D no longer agree -> an error naming the calibration
    wrong = tmp_path / "wrong_lens.json"
    wrong.write_text(json.dumps({**UNREALEGO, "polynomialW2C": [c * 1.1 for c in UNREALEGO["polynomialW2C"]]}))
    assert run((version, wrong, rgb, pose_root, None), tmp_path / "o2", "--splits", "validation") == 2
    assert re.search(r"wrong_lens\.json: the 2D labels of .*Jump/json/frame_0\.json \(left\) lie a median .* px",
                     capsys.readouterr().err)
    # a split file naming a sequence that is not there: an error naming the file and line, or a counted skip
    split = rgb / "validation.txt"
    text = split.read_text()
    split.write_text(text + "/elsewhere/UnrealEgoData/Lab_Scene/Day/rp_eric_rigged_001_ue4/" + GLASSES + "/007/Crawl\n")
    try:
        assert run(mini, tmp_path / "o3", "--splits", "validation") == 2
        assert re.search(r"validation\.txt: line 2: sequence folder .*007/Crawl not found", capsys.readouterr().err)
        assert run(mini, tmp_path / "o4", "--splits", "validation", "--missing-sequences", "skip") == 0
        summary = json.loads((tmp_path / "o4" / "summary.json").read_text())
        assert summary["written"] == {"val": 2} and summary["skipped"] == {"sequence folder not found": 1}
        empty = rgb / "Lab_Scene/Day/rp_eric_rigged_001_ue4" / GLASSES / "007/Crawl"
        (empty / "fisheye_final_image" / "camera_left").mkdir(parents=True)
        assert run(mini, tmp_path / "o4b", "--splits", "validation") == 0
        assert json.loads((tmp_path / "o4b" / "summary.json").read_text())["skipped"] == {"sequence without frames": 1}
        split.write_text(text + text)
        assert run(mini, tmp_path / "o5", "--splits", "validation") == 2
        assert re.search(r"validation\.txt: line 2: sequence .*/001/Jump is listed twice \(also .*validation\.txt: "
                         r"line 1\)", capsys.readouterr().err)
        split.write_text(text + "Lab_Scene/Day/rp_eric_rigged_001_ue4/" + GLASSES + "/031/Jump\n")
        assert run(mini, tmp_path / "o6", "--splits", "validation") == 2
        assert re.search(r"validation\.txt: line 2: motion category '031' is none of 001-030", capsys.readouterr().err)
        split.write_text("Jump\n")
        assert run(mini, tmp_path / "o7", "--splits", "validation") == 2
        assert re.search(r"validation\.txt: line 1: 'Jump' names no <Env>", capsys.readouterr().err)
    finally:
        split.write_text(text)


def test_script_runs(mini, tmp_path):
    version, calib, rgb, pose_root, _ = mini
    done = subprocess.run([sys.executable, "data_recipes/unrealego.py", "--root", str(rgb), "--calibration",
                           str(calib), "--out", str(tmp_path / "o"), "--splits", "test", "--pose-root", str(pose_root)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "wrote 1 samples" in done.stdout and "skipped 1: missing json" in done.stdout


def test_protocol_scores_the_written_samples_pelvis_relative(mini, tmp_path):
    """The UnrealEgo protocol on the recipe's samples: the ground truth pose3d - pelvis3d is the planted device pose
    relative to the planted pelvis; a prediction turned 10 degrees about the pelvis scores its known MPJPE and a
    PA-MPJPE of 0."""
    from egopose_pl.evaluation.protocols import unrealego_errors

    *_, expected = mini
    assert run(mini, tmp_path / "o") == 0
    samples = read_all(tmp_path / "o")
    keys = sorted(samples)
    target = np.stack([samples[k].pose3d - samples[k].pelvis3d for k in keys]).astype(np.float64)
    planted = np.stack([ours(expected[k]["device"]) - expected[k]["device"][len(UNREALEGO_JOINTS)] for k in keys])
    np.testing.assert_allclose(target, planted, atol=2e-6)
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    pred = target @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    r = unrealego_errors(pred, target, [samples[k].meta["action"] for k in keys])
    want = np.linalg.norm(pred - target, axis=-1).mean() * 1000
    assert r["mpjpe_mm"] == pytest.approx(want) and r["pa_mpjpe_mm"] == pytest.approx(0, abs=1e-6)
    assert set(r["per_action"]) == {"soccer", "dancing", "jumping", "standing_with_upper_body_movement"}


def test_evaluate_protocol_unrealego_scores_a_two_view_model(mini, tmp_path, capsys):
    """`egopose evaluate --protocol unrealego` of a (barely trained) two-view pose-only lifter on the recipe's
    shards: every sample scored, pelvis-relative, the predicted pelvis its hips' midpoint; the numbers equal the
    protocol recomputed from the written predictions and the shards."""
    from egopose_pl.evaluation import evaluate
    from egopose_pl.evaluation.protocols import unrealego_errors
    from egopose_pl.stages import LiftingStage

    from helpers.stereo import fit_and_save, make_stereo_batch, small

    assert run(mini, tmp_path / "o") == 0
    samples = read_all(tmp_path / "o")
    batch = {k: v for k, v in make_stereo_batch().items() if k != "image"}
    _, checkpoint = fit_and_save(small(LiftingStage), tmp_path, "stereo", [batch])
    out = tmp_path / "eval"
    assert evaluate.main([str(checkpoint), str(tmp_path / "o"), "--out", str(out), "--protocol", "unrealego",
                          "--accelerator", "cpu"]) == 0
    result = json.loads((out / "unrealego.json").read_text())
    with np.load(out / "predictions.npz") as f:
        predicted = dict(zip(f["keys"].tolist(), f["pose3d"]))
    keys = sorted(samples)
    hips = [JOINTS.index("LeftUpLeg"), JOINTS.index("RightUpLeg")]
    pred = np.stack([predicted[k] - predicted[k][hips].mean(0) for k in keys])
    target = np.stack([samples[k].pose3d - samples[k].pelvis3d for k in keys])
    want = unrealego_errors(pred, target, [samples[k].meta["action"] for k in keys])
    assert result["samples"] == len(keys) and result["protocol"] == "unrealego"
    assert result["mpjpe_mm"] == pytest.approx(want["mpjpe_mm"], rel=1e-5)
    assert result["pa_mpjpe_mm"] == pytest.approx(want["pa_mpjpe_mm"], rel=1e-5)
    offset = np.mean([np.linalg.norm(samples[k].pelvis3d - samples[k].pose3d[hips].mean(0)) for k in keys])
    assert result["pelvis_offset_mm"] == pytest.approx(1000 * offset, rel=1e-5)
    assert "UnrealEgo protocol" in (out / "unrealego.md").read_text()


def test_evaluate_protocol_unrealego_without_pelvis3d_is_a_named_error(tmp_path, capsys):
    """Stereo shards whose samples hold no pelvis3d.npy: every sample counted, exit 2 naming the shards."""
    from egopose_pl.evaluation import evaluate
    from egopose_pl.stages import LiftingStage

    from helpers.stereo import fit_and_save, make_stereo_batch, small, write_stereo

    shards = write_stereo(tmp_path / "st", images=False)
    batch = {k: v for k, v in make_stereo_batch().items() if k != "image"}
    _, checkpoint = fit_and_save(small(LiftingStage), tmp_path, "stereo", [batch])
    assert evaluate.main([str(checkpoint), shards, "--out", str(tmp_path / "eval"), "--protocol", "unrealego",
                          "--accelerator", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "holds all 16 joints' 3D and pelvis3d.npy" in err and "'no 3D or no pelvis3d': 6" in err, err
