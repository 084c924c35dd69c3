"""MPII recipe: the real JSON subset in ../shared/data/mpii, a synthetic original-structure .mat, defects."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from egopose_pl.data.check import check_shards
from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.recipes.common import front_facing_camera
from egopose_pl.recipes.mpii import main
from egopose_pl.skeleton import HEATMAP_JOINTS, MPII_JOINTS

MPII = Path(__file__).resolve().parents[3] / "shared" / "data" / "mpii"
# our heatmap joint -> MPII joint (Neck <- thorax; toes absent), typed independently of skeleton.MPII_MAP
OURS_FROM_MPII = {"Neck": "thorax", "LeftArm": "l_shoulder", "LeftForeArm": "l_elbow", "LeftHand": "l_wrist",
                  "RightArm": "r_shoulder", "RightForeArm": "r_elbow", "RightHand": "r_wrist",
                  "LeftUpLeg": "l_hip", "LeftLeg": "l_knee", "LeftFoot": "l_ankle",
                  "RightUpLeg": "r_hip", "RightLeg": "r_knee", "RightFoot": "r_ankle"}


def read_all(out: Path) -> dict:
    return {s.key: s for shard in expand_paths([str(out)]) for s in (decode(r, shard) for r in iter_raw_samples(shard))}


def check_person(s, joints_1based, labelled_vis, center_1based, scale, size=368):
    """Stored kp2d equals the 1-based joints shifted to 0-based and mapped through the scale*200 box."""
    side = round(scale * 200)
    cx, cy = center_1based[0] - 1, center_1based[1] - 1
    x0, y0 = round(cx + 0.5 - side / 2), round(cy + 0.5 - side / 2)
    assert s.meta["crop_box"] == [x0, y0, side]
    k = size / side
    for j, name in enumerate(HEATMAP_JOINTS):
        src = OURS_FROM_MPII.get(name)
        i = MPII_JOINTS.index(src) if src else None
        if i is None or labelled_vis[i] == 0:
            assert list(s.kp2d[j]) == [0, 0, 0], name
        else:
            assert s.kp2d[j, 2] == labelled_vis[i]
            want = (np.asarray(joints_1based[i], float) - 1 - [x0, y0] + 0.5) * k - 0.5
            np.testing.assert_allclose(s.kp2d[j, :2], want, atol=1e-3)


@pytest.mark.skipif(not MPII.is_dir(), reason="../shared/data/mpii not present")
def test_real_json_subset(tmp_path):
    ann = MPII / "test_mpii.json"
    people = json.loads(ann.read_text())
    out = tmp_path / "mpii"
    assert main(["--annotations", str(ann), "--images", str(MPII), "--out", str(out), "--workers", "2",
                 "--chunk-size", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 5} and summary["skipped"] == {}
    samples = read_all(out)
    assert len(samples) == 5
    for p in people:
        s = samples[f"mpii_{Path(p['image']).stem}_0"]
        assert s.meta["image_file"] == p["image"] and s.pose3d is None
        assert s.meta["camera"] == front_facing_camera(368).to_dict()
        vis = [2 if v else 0 for v in p["joints_vis"]]
        check_person(s, p["joints"], vis, p["center"], p["scale"])
    # two people have joints_vis 0 at (-1, -1) for both ankles: stored as visibility 0
    no_ankles = [s for s in samples.values() if s.kp2d[HEATMAP_JOINTS.index("LeftFoot"), 2] == 0]
    assert len(no_ankles) == 2
    assert all(s.kp2d[HEATMAP_JOINTS.index("RightFoot"), 2] == 0 for s in no_ankles)


def struct_array(records: list[dict]) -> np.ndarray:
    """A MATLAB 1xN struct array for scipy.io.savemat."""
    arr = np.zeros((1, len(records)), dtype=[(n, object) for n in records[0]])
    for i, r in enumerate(records):
        for n, v in r.items():
            arr[0, i][n] = v
    return arr


def test_original_mat_structure(tmp_path):
    rng = np.random.default_rng(1)
    images = tmp_path / "images"
    images.mkdir()
    for name in ("000001.jpg", "000002.jpg", "000003.jpg"):
        cv2.imwrite(str(images / name), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))

    def person(n_points, occluded_id, center, scale):
        ids = rng.permutation(16)[:n_points]  # points come in any order; some joints unlabelled
        pts = [{"id": int(k), "x": float(rng.uniform(30, 130)), "y": float(rng.uniform(20, 100)),
                "is_visible": (0 if k == occluded_id else 1) if k % 3 else np.array("1" if k != occluded_id else "0")}
               for k in ids]
        rect = {"x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0, "scale": scale,
                "objpos": {"x": center[0], "y": center[1]}, "annopoints": {"point": struct_array(pts)}}
        return rect, pts

    r1, p1 = person(14, occluded_id=None, center=(80.0, 60.0), scale=0.5)
    r2, p2 = person(16, occluded_id=4, center=(70.0, 50.0), scale=0.4)
    no_points = {"x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0, "scale": 0.3, "objpos": {"x": 5.0, "y": 6.0},
                 "annopoints": np.zeros((0, 0))}
    r3, p3 = person(16, occluded_id=None, center=(50.0, 40.0), scale=0.3)
    test_rect = {"x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0, "scale": 0.3, "objpos": {"x": 5.0, "y": 6.0},
                 "annopoints": np.zeros((0, 0))}
    annolist = struct_array([
        {"image": {"name": "000001.jpg"}, "annorect": struct_array([r1, r2, no_points]), "frame_sec": 0, "vididx": 1},
        {"image": {"name": "000002.jpg"}, "annorect": struct_array([r3]), "frame_sec": 0, "vididx": 2},
        {"image": {"name": "000003.jpg"}, "annorect": struct_array([test_rect]), "frame_sec": 0, "vididx": 3},
        {"image": {"name": "gone.jpg"}, "annorect": struct_array([r3]), "frame_sec": 0, "vididx": 4},
    ])
    mat = tmp_path / "mpii_human_pose_v1_u12_1.mat"
    scipy.io.savemat(str(mat), {"RELEASE": {"annolist": annolist, "img_train": np.array([[1, 1, 0, 1]]),
                                            "version": "12"}})
    out = tmp_path / "out"
    assert main(["--annotations", str(mat), "--images", str(images), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 3, "test": 0}
    assert summary["skipped"] == {"no joint annotation": 2, "missing image": 1}
    samples = read_all(out)
    assert set(samples) == {"mpii_000001_0", "mpii_000001_1", "mpii_000002_0"}
    for key, (rect, pts) in {"mpii_000001_0": (r1, p1), "mpii_000001_1": (r2, p2), "mpii_000002_0": (r3, p3)}.items():
        joints, vis = np.full((16, 2), -1.0), [0] * 16
        for pt in pts:
            joints[pt["id"]] = [pt["x"], pt["y"]]
            vis[pt["id"]] = 1 if int(np.asarray(pt["is_visible"]).item()) == 0 else 2
        check_person(samples[key], joints, vis, (rect["objpos"]["x"], rect["objpos"]["y"]), rect["scale"])
    assert samples["mpii_000001_1"].kp2d[HEATMAP_JOINTS.index("LeftLeg"), 2] == 1  # id 4 = l_knee occluded


def test_json_defects(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.jpg"), np.full((50, 60, 3), 90, np.uint8))
    (images / "corrupt.jpg").write_bytes(b"garbage")
    good = {"image": "a.jpg", "center": [30.0, 25.0], "scale": 0.2, "joints": [[20.0, 20.0]] * 16,
            "joints_vis": [1] * 16}
    people = [good, dict(good, image="missing.jpg"), dict(good, image="corrupt.jpg"),
              dict(good, joints=[[1.0, 1.0]] * 15), dict(good, joints_vis=[1] * 15),
              dict(good, joints=[[float("nan"), 1.0]] + [[1.0, 1.0]] * 15), dict(good, scale=0),
              dict(good, joints_vis=[0] * 16), good]
    ann = tmp_path / "valid.json"
    ann.write_text(json.dumps(people))
    out = tmp_path / "out"
    assert main(["--annotations", str(ann), "--images", str(images), "--out", str(out), "--size", "32"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"val": 2}
    assert summary["skipped"] == {"missing image": 1, "unreadable image": 1, "wrong joint count": 2,
                                  "non-finite values": 1, "bad scale or centre": 1, "no labelled joint": 1}
    # person index = position among the records of that image in the file (skipped ones included)
    assert set(read_all(out)) == {"mpii_a_0", "mpii_a_6"}
    ann.write_text('{"not": "a list"}')
    assert main(["--annotations", str(ann), "--images", str(images), "--out", str(out)]) == 2
    assert "mpii.py: error: " in capsys.readouterr().err.splitlines()[-1]


@pytest.mark.skipif(not MPII.is_dir(), reason="../shared/data/mpii not present")
def test_data_recipes_script(tmp_path):
    script = Path(__file__).resolve().parents[2] / "data_recipes" / "mpii.py"
    out = tmp_path / "o"
    done = subprocess.run([sys.executable, str(script), "--annotations", str(MPII / "test_mpii.json"), "--images",
                           str(MPII), "--out", str(out), "--image-format", "png"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "wrote 5 samples" in done.stdout
    report = check_shards([str(out)], progress=False)
    assert report.errors == [] and report.samples == 5 and report.by_source == {"mpii": 5}
