"""COCO recipe: the real 4-image subset in ../shared/data/coco, and synthetic defects."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.recipes.coco import main
from egopose_pl.recipes.common import front_facing_camera
from egopose_pl.skeleton import COCO_JOINTS, HEATMAP_JOINTS

COCO = Path(__file__).resolve().parents[3] / "shared" / "data" / "coco"


def read_all(out: Path) -> dict:
    return {s.key: s for shard in expand_paths([str(out)]) for s in (decode(r, shard) for r in iter_raw_samples(shard))}


def expected_kp15(kp17: np.ndarray) -> np.ndarray:
    """Independent mapping: (17, 3) COCO -> (15, 3) in source pixels, per the documented rules."""
    c = {n: kp17[i] for i, n in enumerate(COCO_JOINTS)}
    out = np.zeros((15, 3))
    for j, name in enumerate(HEATMAP_JOINTS):
        if name == "Neck":
            ls, rs = c["left_shoulder"], c["right_shoulder"]
            if ls[2] > 0 and rs[2] > 0:
                out[j] = [(ls[0] + rs[0]) / 2, (ls[1] + rs[1]) / 2, min(ls[2], rs[2])]
            continue
        if "Toe" in name:
            continue
        side = "left" if name.startswith("Left") else "right"
        part = {"Arm": "shoulder", "ForeArm": "elbow", "Hand": "wrist", "UpLeg": "hip", "Leg": "knee",
                "Foot": "ankle"}[name.removeprefix("Left").removeprefix("Right")]
        if c[f"{side}_{part}"][2] > 0:
            out[j] = c[f"{side}_{part}"]
    return out


@pytest.mark.skipif(not COCO.is_dir(), reason="../shared/data/coco not present")
def test_real_subset(tmp_path):
    ann_file = COCO / "test_coco.json"
    data = json.loads(ann_file.read_text())
    raw_vis = Counter(int(v) for a in data["annotations"] for v in a["keypoints"][2::3])
    assert raw_vis == {2: 164, 1: 17, 0: 57}  # SOURCES.md
    out = tmp_path / "coco"
    assert main(["--annotations", str(ann_file), "--images", str(COCO), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"val": 12}
    assert summary["skipped"] == {"no labelled keypoints": 2}
    samples = read_all(out)
    assert Counter(s.meta["frame"] for s in samples.values()) == {785: 1, 40083: 2, 196141: 4, 197388: 5}
    anns = {a["id"]: a for a in data["annotations"]}
    assert {s.meta["annotation_id"] for s in samples.values()} == {i for i, a in anns.items() if a["num_keypoints"] > 0}
    kept_vis = Counter()
    for s in samples.values():
        ann = anns[s.meta["annotation_id"]]
        kp17 = np.asarray(ann["keypoints"], float).reshape(17, 3)
        kept_vis.update(kp17[:, 2].astype(int).tolist())
        want = expected_kp15(kp17)
        x, y, w, h = ann["bbox"]
        side = round(max(w, h) * 1.25)
        x0, y0 = round(x + w / 2 + 0.5 - side / 2), round(y + h / 2 + 0.5 - side / 2)
        assert s.meta["crop_box"] == [x0, y0, side]
        scale = 368 / side
        labelled = want[:, 2] > 0
        np.testing.assert_array_equal(s.kp2d[:, 2], want[:, 2])
        np.testing.assert_allclose(s.kp2d[labelled, :2], (want[labelled, :2] - [x0, y0] + 0.5) * scale - 0.5, atol=1e-3)
        assert (s.kp2d[~labelled, :2] == 0).all()
        assert s.pose3d is None and s.meta["source"] == "coco" and s.meta["action_category"] is None
        assert s.meta["camera"] == front_facing_camera(368).to_dict()
        # the crop really is that part of the image
        img = cv2.cvtColor(cv2.imread(str(COCO / s.meta["image_file"])), cv2.COLOR_BGR2RGB)
        affine = np.array([[scale, 0, scale * (0.5 - x0) - 0.5], [0, scale, scale * (0.5 - y0) - 0.5]])
        ref = cv2.warpAffine(img, affine, (368, 368), flags=cv2.INTER_LINEAR)
        assert np.abs(s.image.astype(int) - ref).mean() < 6
    # the 12 kept people carry all 164 v=2 and 17 v=1 keypoints; the 2 dropped ones had 34 v=0
    assert kept_vis == {2: 164, 1: 17, 0: 57 - 34}


def _person(rng, image_id, ann_id, **over):
    kp = np.zeros((17, 3))
    kp[:, 0], kp[:, 1], kp[:, 2] = rng.uniform(20, 60, 17), rng.uniform(10, 70, 17), 2
    ann = {"id": ann_id, "image_id": image_id, "iscrowd": 0, "num_keypoints": 17, "bbox": [15, 5, 50, 70],
           "keypoints": kp.ravel().tolist(), "category_id": 1}
    ann.update(over)
    return ann


def test_defects_are_counted(tmp_path, capsys):
    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.jpg", "b.jpg"):
        cv2.imwrite(str(images / name), rng.integers(0, 255, (80, 90, 3), dtype=np.uint8))
    (images / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    nan_kp = _person(rng, 1, 16)["keypoints"]
    nan_kp[3] = float("nan")
    data = {
        "images": [{"id": 1, "file_name": "a.jpg", "width": 90, "height": 80},
                   {"id": 2, "file_name": "missing.jpg", "width": 90, "height": 80},
                   {"id": 3, "file_name": "corrupt.jpg", "width": 90, "height": 80},
                   {"id": 4, "file_name": "b.jpg", "width": 100, "height": 80}],
        "annotations": [_person(rng, 1, 11), _person(rng, 1, 12, iscrowd=1),
                        _person(rng, 1, 13, keypoints=[0.0] * 51, num_keypoints=0),
                        _person(rng, 1, 14, keypoints=[1.0] * 48), _person(rng, 1, 15, bbox=[1, 1, 0, 5]),
                        _person(rng, 1, 16, keypoints=nan_kp), _person(rng, 2, 21), _person(rng, 2, 22),
                        _person(rng, 3, 31), _person(rng, 4, 41), _person(rng, 9, 91)],
        "categories": [{"id": 1, "name": "person", "keypoints": list(COCO_JOINTS)}],
    }
    ann_file = tmp_path / "person_keypoints_train.json"
    ann_file.write_text(json.dumps(data))
    out = tmp_path / "out"
    assert main(["--annotations", str(ann_file), "--images", str(images), "--out", str(out), "--size", "64"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 1}
    assert summary["skipped"] == {"iscrowd": 1, "no labelled keypoints": 1, "wrong keypoint count": 1,
                                  "empty bbox": 1, "non-finite values": 1, "missing image": 2,
                                  "unreadable image": 1, "image size disagrees with the annotations": 1,
                                  "annotation of an unknown image id": 1}
    assert any("missing.jpg" in e for e in summary["skipped_examples"])
    (s,) = read_all(out).values()
    assert s.image.shape == (64, 64, 3) and s.meta["annotation_id"] == 11
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    capsys.readouterr()
    assert main(["--annotations", str(bad), "--images", str(images), "--out", str(out)]) == 2
    assert re.fullmatch(r"coco\.py: error: .*bad\.json: cannot read the annotations: .*\n", capsys.readouterr().err)
