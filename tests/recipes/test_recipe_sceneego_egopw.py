"""SceneEgo and EgoPW recipes on miniatures of their released layouts (pickled labels, syn.json, imgs/)."""

from __future__ import annotations

import json
import os
import pickle
import re

import numpy as np
import pytest

from egopose_pl.recipes import egopw, sceneego

from helpers.mpi_miniatures import check_sample, random_pose, write_calibration, write_frame
from helpers.shards import read_all

SYNC = {"ego": 100, "ext": 40}  # ego frame = ext_id - 40 + 100
ENTRIES = {"new_jian1": 4}  # entries per sequence (1 elsewhere); new_jian1 holds the defects
DEFECTS = {("new_jian1", 1): "no_gt", ("new_jian1", 2): "missing_image", ("new_jian1", 3): "bad_shape"}


def _entry(ext_id, pose):
    return {"ext_id": ext_id, "ego_pose_gt": pose, "ext_pose_gt": np.zeros((15, 3)), "image_name": f"ext_{ext_id}.jpg",
            "ego_camera_matrix": np.eye(4), "calib_board_pose": np.eye(4)}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("sceneego")
    rng = np.random.default_rng(1)
    expected = {}
    for split, seqs in sceneego.SPLITS.items():
        for seq in seqs:
            folder = root / seq
            (folder / "imgs").mkdir(parents=True)
            (folder / "syn.json").write_text(json.dumps(SYNC))
            entries = []
            for i in range(ENTRIES.get(seq, 1)):
                defect, ext_id, pose = DEFECTS.get((seq, i)), 40 + 3 * i, random_pose(rng)
                frame = ext_id - SYNC["ext"] + SYNC["ego"]
                entries.append(_entry(ext_id, None if defect == "no_gt" else
                                      np.zeros((16, 3)) if defect == "bad_shape" else pose.astype(np.float32)))
                if defect != "missing_image":
                    image = write_frame(folder / "imgs" / f"img_{frame:06d}.jpg", rng)
                if defect is None:
                    expected[f"{seq}_{frame:06d}"] = (split, seq, frame, i, pose.astype(np.float32), image)
            (folder / "local_pose_gt.pkl").write_bytes(pickle.dumps(entries, protocol=2))
    return root, write_calibration(root / "calib.json"), expected


def test_sceneego_every_sample_matches_the_miniature(scene, tmp_path):
    root, calib, expected = scene
    out = tmp_path / "shards"
    args = ["--root", str(root), "--calibration", str(calib), "--out", str(out), "--chunk-size", "2"]
    assert sceneego.main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"test": 4, "train": 5}
    assert summary["skipped"] == {"no ego_pose_gt": 1, "missing image": 1,
                                  "malformed ego_pose_gt (not 15 x 3 finite numbers)": 1}
    assert any("new_jian1/local_pose_gt.pkl: entry 1 (frame 103)" in e for e in summary["skipped_examples"])
    assert any("new_jian1/imgs/img_000106.jpg" in e for e in summary["skipped_examples"])
    samples = read_all(out)
    assert set(samples) == set(expected)
    for key, (split, seq, frame, entry, pose, image) in expected.items():
        m = samples[key].meta
        assert (m["source"], m["split"], m["sequence"], m["frame"], m["entry"]) == \
            ("sceneego", split, seq, frame, entry)
        assert m["subject"] == seq.removeprefix("new_")[:-1] and "pseudo_gt" not in m
        check_sample(samples[key], pose.astype(np.float64), image)


def test_sceneego_splits_and_errors(scene, tmp_path, capsys):
    root, calib, _ = scene
    out = tmp_path / "o"
    assert sceneego.main(["--root", str(root), "--calibration", str(calib), "--out", str(out), "--splits", "test"]) == 0
    assert json.loads((out / "summary.json").read_text())["written"] == {"test": 4}
    lone = tmp_path / "lone"
    (lone / "new_jian1").mkdir(parents=True)
    args = ["--root", str(lone), "--calibration", str(calib), "--out", str(tmp_path / "o2"), "--splits", "test"]
    (lone / "new_jian1" / "syn.json").write_text(json.dumps({"ego": 1}))
    assert sceneego.main(args) == 2
    assert re.search(r"new_jian1/syn\.json: key 'ext' must be an integer", capsys.readouterr().err)
    (lone / "new_jian1" / "syn.json").write_text(json.dumps(SYNC))
    (lone / "new_jian1" / "local_pose_gt.pkl").write_bytes(pickle.dumps([{"ego_pose_gt": None}]))
    assert sceneego.main(args) == 2
    assert re.search(r"new_jian1/local_pose_gt\.pkl: entry 0: 'ext_id' must be an integer", capsys.readouterr().err)
    (lone / "new_jian1" / "local_pose_gt.pkl").write_bytes(pickle.dumps([_entry(40, np.zeros((15, 3)))]))
    assert sceneego.main(args) == 2
    assert re.search(r"new_jian2: sequence folder not found", capsys.readouterr().err)


class RunsCode:
    """A pickle that runs a shell command when loaded by an unrestricted unpickler."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class Point:
    def __init__(self, x):
        self.x = x


@pytest.mark.parametrize("payload", ["code", "object"])
def test_label_pickles_go_through_the_restricted_unpickler(tmp_path, capsys, payload):
    marker = tmp_path / "ran"
    bad = RunsCode(marker) if payload == "code" else Point(np.zeros((15, 3)))
    seq = tmp_path / "sceneego" / "new_jian1"
    (seq / "imgs").mkdir(parents=True)
    (seq / "syn.json").write_text(json.dumps(SYNC))
    (seq / "local_pose_gt.pkl").write_bytes(pickle.dumps([_entry(40, bad)]))
    calib = write_calibration(tmp_path / "calib.json")
    assert sceneego.main(["--root", str(seq.parent), "--calibration", str(calib), "--out", str(tmp_path / "o"),
                          "--splits", "test"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"new_jian1/local_pose_gt\.pkl: refusing to unpickle (posix\.system|.*Point)", err), err
    pw = tmp_path / "egopw" / "jian" / "seq1"
    pw.mkdir(parents=True)
    labels = [{"image_path": "imgs/img_000001.jpg", "optimized_local_pose": bad}]
    (pw / "pseudo_gt.pkl").write_bytes(pickle.dumps(labels))
    out = str(tmp_path / "o2")
    assert egopw.main(["--root", str(tmp_path / "egopw"), "--calibration", str(calib), "--out", out]) == 2
    assert re.search(r"seq1/pseudo_gt\.pkl: refusing to unpickle", capsys.readouterr().err)
    assert not marker.exists()


@pytest.fixture(scope="module")
def wild(tmp_path_factory):
    root = tmp_path_factory.mktemp("egopw")
    rng = np.random.default_rng(2)
    expected = {}
    for identity, seq, n in (("jian", "jian_seq1", 4), ("diogo", "diogo_seq2", 1)):
        folder = root / identity / seq
        entries = []
        for i in range(n):
            name = f"img_{10 + i:06d}.jpg"
            pose = random_pose(rng)
            # the released paths are the authors' absolute ones: the file name is looked up under imgs/
            path = f"/CT/EgoMocap/work/{identity}/{seq}/imgs/{name}" if i % 2 else f"imgs/{name}"
            entries.append({"image_path": path, "optimized_local_pose": np.zeros((15, 2)) if i == 3 else pose})
            if i != 2:  # entry 2's image is missing
                image = write_frame(folder / "imgs" / name, rng)
            if i < 2:
                expected[f"{identity}_{seq}_img_{10 + i:06d}"] = (identity, seq, 10 + i, i, pose, image)
        (folder / "pseudo_gt.pkl").write_bytes(pickle.dumps(entries))
    return root, write_calibration(root / "calib.json"), expected


def test_egopw_every_sample_matches_the_miniature(wild, tmp_path):
    root, calib, expected = wild
    out = tmp_path / "shards"
    assert egopw.main(["--root", str(root), "--calibration", str(calib), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 3}
    assert summary["skipped"] == {"missing image": 1,
                                  "malformed optimized_local_pose (not 15 x 3 finite numbers)": 1}
    samples = read_all(out)
    assert set(samples) == set(expected)
    for key, (identity, seq, frame, entry, pose, image) in expected.items():
        m = samples[key].meta
        assert (m["source"], m["split"], m["subject"], m["sequence"], m["frame"]) == ("egopw", "train", identity, seq,
                                                                                       frame)
        assert m["pseudo_gt"] is True and m["entry"] == entry
        assert m["image_file"] == f"{identity}/{seq}/imgs/img_{frame:06d}.jpg"
        check_sample(samples[key], pose, image)


def test_ocam_samples_train_through_the_fisheye_augmentation(scene, wild, tmp_path):
    """SceneEgo + EgoPW shards mixed in training batches with the fisheye profile: the ocam camera in the batch, the
    Head (absent from the 15 joints) unknown in pose3d_mask and without a 2D target."""
    from egopose_pl.data.batch import CAMERA_MODEL_IDS
    from egopose_pl.data.datamodule import EgoPoseDataModule
    from egopose_pl.data.sources import SourceConfig
    from egopose_pl.skeleton import JOINTS

    outs = {}
    for name, recipe, (root, calib, _) in (("sceneego", sceneego, scene), ("egopw", egopw, wild)):
        outs[name] = tmp_path / name
        assert recipe.main(["--root", str(root), "--calibration", str(calib), "--out", str(outs[name])]) == 0
    dm = EgoPoseDataModule(train_sources=[SourceConfig("sceneego", [f"{outs['sceneego']}/train-*.tar"], 0.5),
                                          SourceConfig("egopw", [str(outs["egopw"])], 0.5)],
                           batch_size=4, num_workers=0, image_size=64, batches_per_epoch=2, shuffle_buffer=4)
    for batch in dm.train_dataloader():
        assert (batch["camera_model"] == CAMERA_MODEL_IDS["ocam"]).all() and batch["has_3d"].all()
        assert (batch["pose3d_mask"][:, JOINTS.index("Head")] == 0).all()
        assert (batch["pose3d_mask"].sum(1) == 15).all() and batch["image"].isfinite().all()
        assert batch["joint_weight"].shape == (4, 15)
