"""Mo2Cap2 test-set recipe on a miniature of the released TestSet folder, and `egopose evaluate --protocol mo2cap2`
on it with a tiny end-to-end checkpoint."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import scipy.io

from egopose_pl.recipes.mo2cap2 import main

from helpers.mpi_miniatures import check_sample, random_pose, write_calibration, write_frame
from helpers.shards import read_all

# weipeng: rows for frames 387-392; frame 389's image is missing, frame 393 has an image but no row (the row
# count disagrees), .png. olek: rows for 158-2843 (most without an image), images 2839-2842 (.jpg): 2841 and
# 2842 lie outside every action range.
WEIPENG_ROWS, WEIPENG_IMAGES = range(387, 393), (387, 388, 390, 391, 392, 393)
OLEK_ROWS, OLEK_IMAGES = range(158, 2844), (2839, 2840, 2841, 2842)
NAN_FRAME = 391  # a non-finite GT row


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("mo2cap2") / "TestSet"
    rng = np.random.default_rng(0)
    expected = {}
    for seq, rows, frames, name, ext in (
            ("weipeng_studio", WEIPENG_ROWS, WEIPENG_IMAGES, "frame_c_0_f_{:04d}", ".png"),
            ("olek_outdoor", OLEK_ROWS, OLEK_IMAGES, "fc2_save_2017-10-11-135418-{:04d}", ".jpg")):
        poses = np.stack([random_pose(rng) for _ in rows])
        if seq == "weipeng_studio":
            poses[NAN_FRAME - rows[0], 3, 0] = np.nan
        (root / seq).mkdir(parents=True)
        scipy.io.savemat(root / f"{seq}_gt.mat", {"pose_gt": poses * 1000.0})
        for f in frames:
            image = write_frame(root / seq / (name.format(f) + ext), rng)
            if f in rows and f != NAN_FRAME:
                expected[f"{seq}_{f:04d}"] = (seq, f, f - rows[0], poses[f - rows[0]], image)
    (root / "weipeng_studio" / "notes.txt").write_text("not an image")
    return root, write_calibration(root.parent / "fisheye.calibration.json"), expected


def test_every_sample_matches_the_miniature(dataset, tmp_path, capsys):
    root, calib, expected = dataset
    out = tmp_path / "shards"
    assert main(["--root", str(root), "--calibration", str(calib), "--out", str(out), "--chunk-size", "2",
                 "--workers", "2"]) == 0
    assert "wrote 8 samples" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"test": 8}
    assert summary["skipped"] == {"GT row without an image": 1 + len(OLEK_ROWS) - len(OLEK_IMAGES),
                                  "image without a GT row": 1, "non-finite 3D": 1}
    assert summary["counted"] == {"frames_without_action": {"olek_outdoor": 2}}
    samples = read_all(out)
    assert set(samples) == set(expected)
    actions = {"weipeng_studio": {387: "walking", 388: "walking", 390: "walking", 392: "walking"},
               "olek_outdoor": {2839: "crawling", 2840: "crawling", 2841: None, 2842: None}}
    for key, (seq, frame, row, pose_mm, image) in expected.items():
        s = samples[key]
        m = s.meta
        assert (m["source"], m["split"], m["sequence"], m["frame"], m["gt_row"]) == ("mo2cap2", "test", seq, frame, row)
        assert m["subject"] == seq.split("_")[0] and m["action"] == actions[seq][frame] and m["action_category"] is None
        check_sample(s, pose_mm, image)


def test_without_action_skip_and_resume(dataset, tmp_path):
    root, calib, _ = dataset
    out = tmp_path / "shards"
    args = ["--root", str(root), "--calibration", str(calib), "--out", str(out), "--without-action", "skip"]
    assert main(args) == 0
    first = json.loads((out / "summary.json").read_text())
    assert first["written"] == {"test": 6} and first["skipped"]["frame outside every action range"] == 2
    # one worker: the chunks in order, weipeng's unpaired rows and images among the first 50 examples
    assert any("weipeng_studio_gt.mat: row 2 (frame 389)" in e for e in first["skipped_examples"])
    assert any("frame_c_0_f_0393.png: frame 393" in e for e in first["skipped_examples"])
    assert main(args) == 0
    second = json.loads((out / "summary.json").read_text())
    assert second["resumed_chunks"] == len(list((out / ".done").glob("*.json")))
    assert (second["written"], second["skipped"]) == (first["written"], first["skipped"])
    assert main(args[:-1] + ["keep"]) == 2  # other options in the same --out


def test_sorted_pairing_refuses_counts_that_disagree(dataset, tmp_path, capsys):
    root, calib, _ = dataset
    assert main(["--root", str(root), "--calibration", str(calib), "--out", str(tmp_path / "o"),
                 "--pairing", "sorted"]) == 2
    assert re.search(r"olek_outdoor_gt\.mat: 'pose_gt' has 2686 rows but olek_outdoor/ has 4 images: --pairing sorted",
                     capsys.readouterr().err)


def test_bad_inputs_name_file_and_key(dataset, tmp_path, capsys):
    root, calib, _ = dataset
    bad = tmp_path / "TestSet"
    for seq in ("weipeng_studio", "olek_outdoor"):
        (bad / seq).mkdir(parents=True)
        scipy.io.savemat(bad / f"{seq}_gt.mat", {"pose_gt": np.zeros((3, 16, 3))})
    args = ["--root", str(bad), "--calibration", str(calib), "--out", str(tmp_path / "o")]
    assert main(args) == 2
    assert re.search(r"weipeng_studio_gt\.mat: 'pose_gt' must be \(N, 15, 3\)", capsys.readouterr().err)
    scipy.io.savemat(bad / "weipeng_studio_gt.mat", {"other": np.zeros(3)})
    assert main(args) == 2
    assert "weipeng_studio_gt.mat: lacks the variable 'pose_gt'" in capsys.readouterr().err
    broken = tmp_path / "calib.json"
    broken.write_text(json.dumps({"size": [1280, 1024]}))
    assert main(["--root", str(root), "--calibration", str(broken), "--out", str(tmp_path / "o2")]) == 2
    assert "calib.json: calibration lacks key 'polynomialC2W'" in capsys.readouterr().err


def test_evaluate_mo2cap2_and_sceneego_protocols_on_the_miniature(dataset, tmp_path, capsys):
    """`egopose evaluate --protocol mo2cap2` (and sceneego) with a tiny end-to-end checkpoint on the recipe's
    shards: the ocam samples go through the datamodule; the number is meaningless, the path is what is tested."""
    import torch

    from egopose_pl.evaluation import evaluate
    from egopose_pl.models import HeatmapNetConfig, LifterConfig
    from egopose_pl.stages import EndToEnd

    from helpers.stage_batches import make_batch, save_stage

    root, calib, expected = dataset
    shards = tmp_path / "shards"
    assert main(["--root", str(root), "--calibration", str(calib), "--out", str(shards)]) == 0
    torch.manual_seed(0)
    ckpt = save_stage(EndToEnd(image_size=64, heatmap_net=HeatmapNetConfig(18, 16), lifter=LifterConfig(hidden=32)),
                      tmp_path / "e2e.ckpt", make_batch(2, image_size=64))
    out = tmp_path / "eval"
    capsys.readouterr()
    assert evaluate.main([str(ckpt), str(shards), "--out", str(out), "--protocol", "mo2cap2"]) == 0
    assert f"{len(expected)} samples" in capsys.readouterr().out
    data = json.loads((out / "mo2cap2.json").read_text())
    assert data["samples"] == len(expected) and data["skipped"] == {"no 3D": 0, "a Mo2Cap2 joint unknown": 0}
    assert set(data["per_action"]) == {"walking", "crawling"}  # the two frames without an action: in All only
    assert data["per_action"]["walking"]["samples"] == 4 and data["per_action"]["crawling"]["samples"] == 2
    assert np.isfinite(data["mpjpe_mm"]) and data["pa_mpjpe_mm"] < data["mpjpe_mm"]
    assert "| crawling | 2 |" in (out / "mo2cap2.md").read_text()
    assert evaluate.main([str(ckpt), str(shards), "--out", str(out), "--protocol", "sceneego"]) == 0
    scene = json.loads((out / "sceneego.json").read_text())
    assert {k: v["samples"] for k, v in scene["per_sequence"].items()} == {"weipeng_studio": 4, "olek_outdoor": 4}
    assert scene["mpjpe_mm"] == pytest.approx(data["mpjpe_mm"])  # the same metric, other groups
    assert "| olek_outdoor | 4 |" in (out / "sceneego.md").read_text()
