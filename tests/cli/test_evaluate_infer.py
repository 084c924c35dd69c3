"""`egopose evaluate` and `egopose infer` on tiny real stage checkpoints saved through a real Trainer."""

import json

import cv2
import numpy as np
import pytest
import torch

from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.evaluation import evaluate
from egopose_pl.evaluation.metrics import mpjpe
from egopose_pl.inference import infer
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.skeleton import JOINTS
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, load_stage

from helpers.shards import write_fisheye_shards
from helpers.stage_batches import make_batch, save_stage

S = 64  # tiny input: 7x7 heatmaps


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("evinf")
    shards, keys = write_fisheye_shards(d / "shards", n_shards=2, per_shard=3, size=S)
    batch = make_batch(2, image_size=S)
    ck = {
        "lift": save_stage(LiftingStage(image_size=S, lifter=LifterConfig(hidden=32)), d / "lift.ckpt", batch),
        "e2e": save_stage(EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 16), lifter=LifterConfig(hidden=32)),
                     d / "e2e.ckpt", batch),
        "hm": save_stage(HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 16)), d / "hm.ckpt", batch),
    }
    camera = synthetic_equidistant_camera(S, 190.0)
    (d / "camera.json").write_text(json.dumps(camera.to_dict()))
    images = d / "images"
    images.mkdir()
    g = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(images / f"f{i}.png"), g.integers(0, 255, (S, S, 3), dtype=np.uint8))
    return {"dir": d, "shards": d / "shards", "keys": keys, "ckpt": ck, "camera": d / "camera.json", "images": images}


def lifter_prediction(work) -> tuple[torch.Tensor, dict]:
    """The saved lifter's (6, 16, 3) prediction on the datamodule's pose-only batch of all 6 samples, and that batch."""
    model = load_stage(work["ckpt"]["lift"])
    dm = EgoPoseDataModule(test_sources=[SourceConfig("x", [str(work["shards"])], augmentation="none")],
                           batch_size=6, num_workers=0, image_size=S, pose_only=True)
    batch = next(iter(dm.test_dataloader()))
    with torch.no_grad():
        return model(batch).pose3d, batch


def test_evaluate_lifting_matches_direct_computation(work, capsys):
    out = work["dir"] / "eval_lift"
    assert evaluate.main([str(work["ckpt"]["lift"]), str(work["shards"]), "--out", str(out), "--batch-size", "4"]) == 0
    assert "6 samples" in capsys.readouterr().out
    data = json.loads((out / "results.json").read_text())
    assert data["samples"] == 6 and data["stage"] == "LiftingStage" and data["test_loss"] > 0
    assert data["per_action"]["Talking"] == pytest.approx(data["mpjpe_mm"]) and data["per_action"]["Gaming"] is None
    assert set(data["per_joint"]) == set(JOINTS) and data["pa_mpjpe_mm"] < data["mpjpe_mm"]
    assert (out / "results.md").exists() and (out / "results.csv").exists()
    # the same numbers by hand: the stage on the datamodule's pose-only batches, functional MPJPE
    pred, batch = lifter_prediction(work)
    assert data["mpjpe_mm"] == pytest.approx(1000 * float(mpjpe(pred, batch["pose3d"], batch["pose3d_mask"])), rel=1e-5)


def test_evaluate_recenter_scores_the_prediction_on_its_own_neck(work, capsys):
    """Default: the prediction as output (the Neck's own error kept); --recenter: moved onto its predicted Neck.
    Both match the functional MPJPE computed by hand, and each results.md names its convention."""
    runs = {}
    for name, extra in (("as_output", []), ("recentered", ["--recenter"])):
        out = work["dir"] / f"eval_{name}"
        assert evaluate.main([str(work["ckpt"]["lift"]), str(work["shards"]), "--out", str(out), *extra]) == 0
        runs[name] = (json.loads((out / "results.json").read_text()), (out / "results.md").read_text())
    assert capsys.readouterr().out.strip().splitlines()[-1] == \
        f"results: {out / 'results.json'}, {out / 'results.md'}, {out / 'results.csv'}"
    (plain, plain_md), (centred, centred_md) = runs["as_output"], runs["recentered"]
    assert plain["recentered"] is False and centred["recentered"] is True
    assert plain["per_joint"]["Neck"] > 0 and centred["per_joint"]["Neck"] == 0
    assert "not re-centred on its own Neck" in plain_md
    assert "re-centred on its own Neck (`egopose evaluate --recenter`)" in centred_md
    assert centred["pa_mpjpe_mm"] == pytest.approx(plain["pa_mpjpe_mm"], rel=1e-6)  # Procrustes aligns anyway
    pred, batch = lifter_prediction(work)
    for results, pose in ((plain, pred), (centred, pred - pred[:, :1])):
        expected = 1000 * float(mpjpe(pose, batch["pose3d"], batch["pose3d_mask"]))
        assert results["mpjpe_mm"] == pytest.approx(expected, rel=1e-5)
    assert evaluate.main([str(work["ckpt"]["hm"]), str(work["shards"]), "--recenter"]) == 2
    assert "--recenter does not apply" in capsys.readouterr().err


def test_evaluate_named_sets_each_into_its_folder(work, capsys):
    """--set NAME=SHARDS: each set scored on its own (the same numbers as a plain run on it) into OUT/NAME."""
    out = work["dir"] / "eval_sets"
    one, two = work["shards"] / "s-000000.tar", work["shards"] / "s-000001.tar"
    assert evaluate.main([str(work["ckpt"]["lift"]), "--set", f"first={one}", "--set", f"both={one} {two}",
                          "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "first: 3 samples" in printed and "both: 6 samples" in printed
    first = json.loads((out / "first" / "results.json").read_text())
    both = json.loads((out / "both" / "results.json").read_text())
    assert first["samples"] == 3 and both["samples"] == 6
    assert evaluate.main([str(work["ckpt"]["lift"]), str(one), "--out", str(work["dir"] / "eval_one")]) == 0
    plain = json.loads((work["dir"] / "eval_one" / "results.json").read_text())
    assert first["mpjpe_mm"] == pytest.approx(plain["mpjpe_mm"], rel=1e-6)
    for argv, message in ((["--set", f"x={one}"], "--set needs --out"), ([str(one), "--set", f"x={one}"], "either"),
                          (["--set", "x=", "--out", str(out)], "NAME=SHARDS")):
        with pytest.raises(SystemExit):
            evaluate.main([str(work["ckpt"]["lift"]), *argv])
        assert message in capsys.readouterr().err
    assert evaluate.main([str(work["ckpt"]["lift"]), "--set", f"gone={work['dir'] / 'nope.tar'}", "--out",
                          str(out)]) == 2
    assert "gone: " in capsys.readouterr().err


def test_evaluate_heatmap_stage_writes_pck(work):
    out = work["dir"] / "eval_hm"
    assert evaluate.main([str(work["ckpt"]["hm"]), str(work["shards"] / "s-000000.tar"), "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert "mpjpe_mm" not in data and 0.0 <= data["pck"] <= 1.0 and data["samples"] == 3
    assert "PCK" in (out / "results.md").read_text()


def test_evaluate_default_out_and_official(work):
    assert evaluate.main([str(work["ckpt"]["e2e"]), str(work["shards"]), "--official-counting"]) == 0
    data = json.loads((work["dir"] / "eval_e2e" / "results.json").read_text())
    assert data["official_counting"] is True and data["samples"] == 6 and "pck" in data


def test_evaluate_errors(work, tmp_path, capsys):
    assert evaluate.main([str(tmp_path / "missing.ckpt"), str(work["shards"])]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    assert evaluate.main([str(junk), str(work["shards"])]) == 2
    assert "junk.ckpt" in capsys.readouterr().err
    assert evaluate.main([str(work["ckpt"]["lift"]), str(tmp_path / "nope.tar")]) == 2
    assert "shard not found" in capsys.readouterr().err
    assert evaluate.main([str(work["ckpt"]["hm"]), str(work["shards"]), "--official-counting"]) == 2
    assert "no 3D metrics" in capsys.readouterr().err


def test_infer_images_end_to_end(work, tmp_path, capsys):
    out = tmp_path / "inf"
    rc = infer.main([str(work["images"]), "--checkpoint", str(work["ckpt"]["e2e"]), "--camera", str(work["camera"]),
                     "--out", str(out), "--overlay", "--batch-size", "2"])
    assert rc == 0
    printed = capsys.readouterr()
    assert "infer: 100%" in printed.err and "3/3" in printed.err  # the progress bar counts frames
    assert printed.out.strip() == f"3 frames -> {out / 'poses.npz'}, {out / 'poses.json'}, 3 overlay files in {out}"
    npz = np.load(out / "poses.npz", allow_pickle=False)
    assert npz["pose3d"].shape == (3, 16, 3) and npz["kp2d"].shape == (3, 15, 3)
    assert list(npz["names"]) == ["f0", "f1", "f2"] and list(npz["joints"]) == list(JOINTS)
    doc = json.loads((out / "poses.json").read_text())
    assert doc["units"] == "metres" and len(doc["frames"]) == 3 and doc["model_camera"]["width"] == S
    np.testing.assert_allclose(np.array(doc["frames"][1]["pose3d"]), npz["pose3d"][1], atol=1e-5)
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["f0.png", "f1.png", "f2.png"]
    # the same pose from the model directly (same size: no crop, no resize; RGB, ImageNet normalisation)
    model = load_stage(work["ckpt"]["e2e"])
    rgb = cv2.cvtColor(cv2.imread(str(work["images"] / "f1.png")), cv2.COLOR_BGR2RGB)
    x = (torch.from_numpy(rgb).permute(2, 0, 1).float() / 255 - torch.tensor([0.485, 0.456, 0.406])[:, None, None]) \
        / torch.tensor([0.229, 0.224, 0.225])[:, None, None]
    with torch.no_grad():
        direct = model({"image": x[None]}).pose3d[0].numpy()
    np.testing.assert_allclose(npz["pose3d"][1], direct, atol=1e-5)


def test_a_checkpoint_by_name_from_the_models_folder(work, tmp_path, capsys, monkeypatch):
    """egopose_pl.from_pretrained and `egopose infer --checkpoint NAME` find a released checkpoint by name in
    $EGOPOSE_MODELS (nothing downloaded) and predict what the stage does; a path still works; an unknown name is one
    line naming the folder and the names it holds."""
    import shutil

    import egopose_pl

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(work["ckpt"]["e2e"], models / "synthetic_e2e.ckpt")
    monkeypatch.setenv("EGOPOSE_MODELS", str(models))
    model = egopose_pl.from_pretrained("synthetic_e2e")
    x = torch.randn(2, 3, S, S)
    with torch.no_grad():
        torch.testing.assert_close(model(x), load_stage(work["ckpt"]["e2e"])({"image": x}).pose3d)
        torch.testing.assert_close(egopose_pl.from_pretrained(work["ckpt"]["e2e"])(x), model(x))
    out = tmp_path / "inf"
    assert infer.main([str(work["images"]), "--checkpoint", "synthetic_e2e", "--camera", str(work["camera"]),
                       "--out", str(out)]) == 0
    assert json.loads((out / "poses.json").read_text())["checkpoint"] == str(models / "synthetic_e2e.ckpt")
    capsys.readouterr()
    assert infer.main([str(work["images"]), "--checkpoint", "nosuch", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == (f"egopose infer: checkpoint not found: nosuch (neither a file nor a name in {models}, "
                           "$EGOPOSE_MODELS: synthetic_e2e)")


def test_infer_writes_valid_json_when_a_prediction_is_not_finite(work, tmp_path, capsys, monkeypatch):
    """A frame whose pose comes out NaN (finite weights can still overflow): poses.json stays valid JSON (no
    bare NaN tokens), the frame's pose is null and named in `non_finite_frames` and on stderr."""
    from egopose_pl.inference.model import InferenceModel

    predict = InferenceModel.predict

    def nan_for_the_first(self, image):
        heatmaps, pose = predict(self, image)
        return heatmaps, torch.cat([torch.full_like(pose[:1], float("nan")), pose[1:]])

    monkeypatch.setattr(InferenceModel, "predict", nan_for_the_first)
    out = tmp_path / "nan"
    assert infer.main([str(work["images"]), "--checkpoint", str(work["ckpt"]["e2e"]), "--camera", str(work["camera"]),
                       "--out", str(out), "--batch-size", "3"]) == 0
    doc = json.loads((out / "poses.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in poses.json"))
    assert doc["non_finite_frames"] == ["f0"] and doc["frames"][0]["pose3d"] is None
    assert doc["frames"][1]["pose3d"] is not None
    assert "1 frame(s) with a non-finite prediction, written as null: f0" in capsys.readouterr().err


def test_infer_video_with_heatmap_and_lifter_pair(work, tmp_path):
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (S, S))
    assert writer.isOpened()
    for i in range(4):
        writer.write(np.full((S, S, 3), 40 * i, np.uint8))
    writer.release()
    out = tmp_path / "vid"
    rc = infer.main([str(video), "--heatmap-checkpoint", str(work["ckpt"]["hm"]), "--lifter-checkpoint",
                     str(work["ckpt"]["lift"]), "--camera", str(work["camera"]), "--out", str(out), "--overlay"])
    assert rc == 0
    npz = np.load(out / "poses.npz", allow_pickle=False)
    assert list(npz["names"]) == [f"clip_{i:06d}" for i in range(4)] and list(npz["frame_index"]) == [0, 1, 2, 3]
    cap = cv2.VideoCapture(str(out / "clip_overlay.mp4"))
    frames = 0
    while cap.read()[0]:
        frames += 1
    assert frames == 4


def test_infer_crop_and_resize_follow_the_camera(work):
    cam = synthetic_equidistant_camera(S, 190.0)
    wide = type(cam)(fx=cam.fx * 2, fy=cam.fy * 2, cx=100.0, cy=cam.cy * 2 + 0.5, width=256, height=128)
    prep = infer.Preprocess(wide, S)
    assert (prep.x0, prep.y0, prep.side) == (36, 0, 128)
    point = np.array([[0.3, -0.2, 1.0]])
    # a 3D point projects to the same place through the model camera and through crop + resize
    np.testing.assert_allclose(prep.to_input_pixels(prep.model_camera.project(point)), wide.project(point), atol=1e-9)


def test_infer_errors(work, tmp_path, capsys):
    e2e = str(work["ckpt"]["e2e"])
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"no image")
    assert infer.main([str(bad), "--checkpoint", e2e, "--camera", str(work["camera"]),
                       "--out", str(tmp_path / "o")]) == 2
    assert "bad.png: cannot read as an image" in capsys.readouterr().err
    img = str(work["images"] / "f0.png")
    assert infer.main([img, "--checkpoint", e2e, "--camera", "xr_egopose_raw", "--out", str(tmp_path / "o")]) == 2
    assert "f0.png: image is 64x64 but the camera (preset 'xr_egopose_raw') is 1280x800" in capsys.readouterr().err
    assert infer.main([img, "--checkpoint", str(work["ckpt"]["lift"]), "--camera", str(work["camera"])]) == 2
    assert "cannot read images" in capsys.readouterr().err
    assert infer.main([img, "--checkpoint", str(work["ckpt"]["hm"]), "--camera", str(work["camera"])]) == 2
    assert "holds no lifter" in capsys.readouterr().err
    assert infer.main([img, "--checkpoint", e2e, "--camera", "no_such_preset"]) == 2
    assert "neither a preset" in capsys.readouterr().err
    assert infer.main([str(tmp_path / "missing.jpg"), "--checkpoint", e2e, "--camera", str(work["camera"])]) == 2
    assert "no such file" in capsys.readouterr().err
    assert infer.main([img, "--lifter-checkpoint", str(work["ckpt"]["lift"])]) == 2
    assert "both --heatmap-checkpoint and --lifter-checkpoint" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("kept")
    assert infer.main([img, "--checkpoint", e2e, "--camera", str(work["camera"]),
                       "--out", str(tmp_path / "a_file")]) == 2
    assert f"--out {tmp_path / 'a_file'}: a file; --out names the folder" in capsys.readouterr().err
    assert (tmp_path / "a_file").read_text() == "kept"


def test_infer_raw_xr_egopose_frame_default_camera(work, tmp_path):
    """A 1280x800 frame with the default camera: centred 800 crop at x0 = 255, resized to the model input;
    2D joints come back in frame pixels inside the crop."""
    frame = tmp_path / "raw.jpg"
    cv2.imwrite(str(frame), np.random.default_rng(1).integers(0, 255, (800, 1280, 3), dtype=np.uint8))
    out = tmp_path / "raw"
    assert infer.main([str(frame), "--checkpoint", str(work["ckpt"]["e2e"]), "--out", str(out), "--overlay"]) == 0
    doc = json.loads((out / "poses.json").read_text())
    assert doc["crop"] == {"x0": 255, "y0": 0, "side": 800, "resize": S}
    assert doc["camera"]["width"] == 1280 and doc["model_camera"]["width"] == S
    kp = np.array(doc["frames"][0]["kp2d"])
    assert (kp[:, 0] >= 255 - 0.5).all() and (kp[:, 0] <= 255 + 800).all() and (kp[:, 1] <= 800).all()
    assert cv2.imread(str(out / "figures" / "raw.png")).shape[0] == 360


def test_evaluate_mo2cap2_protocol(work, tmp_path, capsys):
    """--protocol mo2cap2 on the end-to-end checkpoint: the 15 joints by name, numbers equal to the functional
    metrics on predictions.npz against the shards' own 3D; the options are checked."""
    from egopose_pl.data.sample import decode
    from egopose_pl.data.shards import expand_paths, iter_raw_samples
    from egopose_pl.evaluation.metrics import pa_mpjpe
    from egopose_pl.skeleton import MO2CAP2_JOINTS, MO2CAP2_MAP

    ref = tmp_path / "bones.json"
    ref.write_text(json.dumps([0.1] * 14))
    out = tmp_path / "m2c"
    args = [str(work["ckpt"]["e2e"]), str(work["shards"]), "--out", str(out), "--protocol", "mo2cap2"]
    assert evaluate.main([*args, "--bone-lengths", str(ref)]) == 0
    assert "6 samples" in capsys.readouterr().out
    data = json.loads((out / "mo2cap2.json").read_text())
    assert data["samples"] == 6 and set(data["per_action"]) == {"Talking"} and data["procrustes_scale"] is True
    assert "| Talking | 6 |" in (out / "mo2cap2.md").read_text()
    with np.load(out / "predictions.npz") as f:
        pred = dict(zip(f["keys"].tolist(), f["pose3d"]))
    samples = [decode(r, decode_images=False) for u in expand_paths([str(work["shards"])]) for r in iter_raw_samples(u)]
    ours = [JOINTS.index(next(o for o, t in MO2CAP2_MAP.items() if t == n)) for n in MO2CAP2_JOINTS]
    p = np.stack([pred[s.key] for s in samples])[:, ours]
    t = np.stack([s.pose3d - s.pose3d[0] for s in samples])[:, ours]  # Neck-relative, Neck is joint 0
    assert data["mpjpe_mm"] == pytest.approx(1000 * float(mpjpe(p, t)), rel=1e-5)
    assert data["pa_mpjpe_mm"] == pytest.approx(1000 * float(pa_mpjpe(p, t)), rel=1e-5)
    assert data["per_action"]["Talking"]["mpjpe_mm"] == pytest.approx(data["mpjpe_mm"])
    assert data["ba_mpjpe_mm"] > 0 and data["pa_mpjpe_mm"] < data["mpjpe_mm"]
    assert evaluate.main([*args, "--no-procrustes-scale"]) == 0
    rigid = json.loads((out / "mo2cap2.json").read_text())
    assert rigid["procrustes_scale"] is False and "ba_mpjpe_mm" not in rigid
    assert rigid["pa_mpjpe_mm"] == pytest.approx(1000 * float(pa_mpjpe(p, t, scale=False)), rel=1e-5)
    capsys.readouterr()
    assert evaluate.main([str(work["ckpt"]["hm"]), str(work["shards"]), "--protocol", "mo2cap2"]) == 2
    assert "predicts no 3D" in capsys.readouterr().err
    assert evaluate.main([str(work["ckpt"]["e2e"]), str(work["shards"]), "--bone-lengths", str(ref)]) == 2
    assert "belong to --protocol mo2cap2" in capsys.readouterr().err
    ref.write_text(json.dumps([0.1] * 3))
    assert evaluate.main([*args, "--bone-lengths", str(ref)]) == 2
    assert "bones.json: not a reference pose or bone lengths" in capsys.readouterr().err
