"""Human3.6M recipe on an npz + cameras fixture built here (distorted pinhole, odd image sizes)."""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from egopose_pl.camera import Pinhole
from egopose_pl.data.sample import decode
from egopose_pl.data.shards import expand_paths, iter_raw_samples
from egopose_pl.recipes.h36m import main
from egopose_pl.skeleton import H36M_JOINTS, HEATMAP_JOINTS, JOINTS

CAMS = {  # (subject, camera id) -> intrinsics (small images, real-looking distortion)
    ("S1", "54138969"): dict(f=[115.0, 114.8], c=[51.2, 50.3], k=[-0.21, 0.24, -0.0016], p=[-0.0009, -0.0018]),
    ("S9", "55011271"): dict(f=[114.2, 114.1], c=[50.8, 49.1], k=[-0.19, 0.21, -0.0026], p=[0.0011, -0.0005]),
    ("S11", "58860488"): dict(f=[114.9, 115.0], c=[49.7, 50.6], k=[-0.20, 0.22, 0.0], p=[-0.0004, 0.0007]),
    ("S2", "60457274"): dict(f=[114.0, 114.0], c=[50.0, 50.0], k=[0.0, 0.0, 0.0], p=[0.0, 0.0]),
}
ROWS = [  # (subject, camera, action, frame, defect)
    ("S1", "54138969", "Directions_1", 1, None), ("S1", "54138969", "Directions_1", 2, None),
    ("S1", "54138969", "Walking", 3, "nan"), ("S9", "55011271", "Eating_2", 64, None),
    ("S9", "55011271", "Eating_2", 65, None), ("S11", "58860488", "Phoning", 128, "missing_image"),
    ("S11", "58860488", "Phoning", 192, "bad_2d"), ("S11", "58860488", "Phoning", 256, None),
    ("S2", "60457274", "Posing", 1, None),
]


def camera(subject, cam, w=100, h=102):
    c = CAMS[(subject, cam)]
    return Pinhole(fx=c["f"][0], fy=c["f"][1], cx=c["c"][0], cy=c["c"][1], k=tuple(c["k"]), p=tuple(c["p"]),
                   width=w, height=h)


def build(root: Path) -> dict:
    rng = np.random.default_rng(3)
    (root / "images").mkdir(parents=True)
    names, centers, scales, parts, S = [], [], [], [], []
    truth = {}
    for subject, cam, action, frame, defect in ROWS:
        name = f"images/{subject}_{action}.{cam}_{frame:06d}.jpg"
        xyz = np.stack([rng.uniform(-0.4, 0.4, 17), rng.uniform(-0.9, 0.9, 17), rng.uniform(4.5, 5.5, 17)], 1)
        uv = camera(subject, cam).project(xyz)
        part = np.concatenate([uv, np.ones((17, 1))], 1)
        if defect == "bad_2d":
            part[H36M_JOINTS.index("L_wrist"), 0] += 30
        s4 = np.concatenate([xyz, np.ones((17, 1))], 1)
        if defect == "nan":
            s4[3, 1] = np.nan
        center, scale = uv.mean(0) + rng.uniform(-3, 3, 2), rng.uniform(0.4, 0.55)
        if defect != "missing_image":  # 100 x 102: the camera file says nothing about the size
            cv2.imwrite(str(root / name), rng.integers(0, 255, (102, 100, 3), dtype=np.uint8))
        names.append(name), centers.append(center), scales.append(scale), parts.append(part), S.append(s4)
        truth[f"{subject}_{action}_{cam}_{frame:06d}"] = dict(xyz=xyz, subject=subject, action=action, defect=defect)
    np.savez(root / "h36m.npz", imgname=np.array(names), center=np.array(centers), scale=np.array(scales),
             part=np.array(parts), S=np.array(S))
    (root / "cameras.json").write_text(json.dumps({s: {c: v} for (s, c), v in CAMS.items()}))
    # Martinez-style pickle: (subject number, camera index 1-4) -> (R, T, f, c, k, p, name)
    martinez = {(int(s[1:]), ["54138969", "55011271", "58860488", "60457274"].index(c) + 1):
                (np.eye(3), np.zeros((3, 1)), np.array(v["f"])[:, None], np.array(v["c"])[:, None],
                 np.array(v["k"])[:, None], np.array(v["p"])[:, None], c) for (s, c), v in CAMS.items()}
    (root / "cameras.pkl").write_bytes(pickle.dumps(martinez))
    return truth


def read_all(out: Path) -> dict:
    return {s.key: s for shard in expand_paths([str(out)]) for s in (decode(r, shard) for r in iter_raw_samples(shard))}


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("h36m")
    return root, build(root)


def run(root, out, *extra):
    return main(["--npz", str(root / "h36m.npz"), "--images", str(root), "--out", str(out), "--size", "64", *extra])


def test_protocol1_samples_match(fixture, tmp_path):
    root, truth = fixture
    out = tmp_path / "p1"
    assert run(root, out, "--cameras", str(root / "cameras.json")) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["written"] == {"train": 2, "test": 3}
    assert summary["skipped"] == {"non-finite values": 1, "missing image": 1, "subject not in protocol 1": 1,
                                  "2D label disagrees with the projected 3D": 1}
    samples = read_all(out)
    toes = [JOINTS.index("LeftToeBase"), JOINTS.index("RightToeBase")]
    for key, s in samples.items():
        t = truth[key]
        assert s.meta["split"] == ("train" if t["subject"] == "S1" else "test")
        assert s.meta["subject"] == t["subject"] and s.meta["protocol"] == 1
        # our 16 joints from the H36M 17, by name; no toes
        for ours, theirs in (("Neck", "thorax"), ("Head", "head"), ("LeftHand", "L_wrist"), ("RightFoot", "R_foot"),
                             ("LeftUpLeg", "L_hip"), ("RightArm", "R_shoulder")):
            np.testing.assert_allclose(s.pose3d[JOINTS.index(ours)], t["xyz"][H36M_JOINTS.index(theirs)], atol=1e-6)
        assert not s.pose3d_mask[toes].any() and s.pose3d_mask.sum() == 14
        assert (s.pose3d[toes] == 0).all()
        np.testing.assert_allclose(s.pose3d_h36m, t["xyz"], atol=1e-6)  # the 17 joints kept for the protocol
        # the stored 2D is the stored camera's projection of the stored 3D
        cam = s.camera
        assert cam.model == "pinhole" and cam.width == cam.height == 64
        proj = cam.project(s.pose3d.astype(np.float64))[[JOINTS.index(n) for n in HEATMAP_JOINTS]]
        labelled = s.kp2d[:, 2] > 0
        np.testing.assert_allclose(s.kp2d[labelled, :2], proj[labelled], atol=1e-3)
        heat_toes = [HEATMAP_JOINTS.index("LeftToeBase"), HEATMAP_JOINTS.index("RightToeBase")]
        assert (s.kp2d[heat_toes] == 0).all()
        assert labelled.sum() >= 10
        not_toe = ~np.isin(np.arange(15), heat_toes)
        np.testing.assert_array_equal(labelled, not_toe)  # every joint with 3D is labelled
        np.testing.assert_array_equal(s.kp2d[not_toe, 2], np.where(cam.in_image(proj[not_toe]), 2.0, 1.0))
    pinned = samples["S1_Directions_1_54138969_000001"]
    assert pinned.meta["action"] == "Directions" and pinned.meta["camera_id"] == "54138969"


def test_protocol2_and_pickled_cameras(fixture, tmp_path):
    root, _ = fixture
    a, b = tmp_path / "json", tmp_path / "pkl"
    assert run(root, a, "--cameras", str(root / "cameras.json"), "--protocol", "2") == 0
    assert run(root, b, "--cameras", str(root / "cameras.pkl"), "--protocol", "2") == 0
    sa, sb = read_all(a), read_all(b)
    assert json.loads((a / "summary.json").read_text())["written"] == {"train": 4, "test": 1}
    assert {k: s.meta["split"] for k, s in sa.items()} == {k: s.meta["split"] for k, s in sb.items()}
    assert all(sa[k].meta["camera"] == sb[k].meta["camera"] for k in sa)
    assert sa["S9_Eating_2_55011271_000064"].meta["split"] == "train"


def test_test_stride_and_errors(fixture, tmp_path, capsys):
    root, _ = fixture
    assert run(root, tmp_path / "s", "--cameras", str(root / "cameras.json"), "--test-stride", "128") == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["written"] == {"train": 2, "test": 1}  # S11 frame 256 (128 is missing, 192 subsampled)
    assert summary["skipped"]["test frame subsampled (every 128th kept)"] == 3
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({("S1", "54138969"): Evil()}))
    capsys.readouterr()

    def fails(pattern: str, *args) -> None:  # the recipes' one error path: one line, exit 2
        assert main(list(args)) == 2
        err = capsys.readouterr().err
        assert re.fullmatch(rf"h36m\.py: error: .*{pattern}.*\n", err), err

    fails("evil.pkl.*builtins.print", "--npz", str(root / "h36m.npz"), "--images", str(root), "--out",
          str(tmp_path / "e"), "--cameras", str(tmp_path / "evil.pkl"))
    only_s1 = tmp_path / "s1.json"
    only_s1.write_text(json.dumps({"S1": {"54138969": CAMS[("S1", "54138969")]}}))
    fails("no camera for subject S9 camera 55011271", "--npz", str(root / "h36m.npz"), "--images", str(root),
          "--out", str(tmp_path / "m"), "--cameras", str(only_s1))
    np.savez(tmp_path / "bad.npz", imgname=np.array(["x"]), center=np.zeros((1, 2)), scale=np.ones(1),
             S=np.zeros((1, 16, 4)))
    fails("bad.npz.*'S'", "--npz", str(tmp_path / "bad.npz"), "--images", str(root), "--out", str(tmp_path / "b"),
          "--cameras", str(root / "cameras.json"))
    np.savez(tmp_path / "obj.npz", imgname=np.array(["x", 1], dtype=object), center=np.zeros((2, 2)),
             scale=np.ones(2), S=np.zeros((2, 17, 4)))
    fails("obj.npz.*imgname.*pickled", "--npz", str(tmp_path / "obj.npz"), "--images", str(root), "--out",
          str(tmp_path / "b"), "--cameras", str(root / "cameras.json"))


def test_evaluate_h36m_protocol_on_the_recipe_shards(fixture, tmp_path, capsys):
    """`egopose evaluate --protocol h36m` with a tiny end-to-end checkpoint: protocol 1 and 2 per action against the
    kept 17 joints, equal to h36m_errors on the written predictions (the number is meaningless, the path is tested)."""
    import torch

    from egopose_pl.evaluation import evaluate
    from egopose_pl.evaluation.protocols import h36m_errors, to_h36m
    from egopose_pl.models import HeatmapNetConfig, LifterConfig
    from egopose_pl.stages import EndToEnd

    from helpers.stage_batches import make_batch, save_stage

    root, truth = fixture
    shards = tmp_path / "p1"
    assert run(root, shards, "--cameras", str(root / "cameras.json")) == 0
    torch.manual_seed(0)
    ckpt = save_stage(EndToEnd(image_size=64, heatmap_net=HeatmapNetConfig(18, 16), lifter=LifterConfig(hidden=32)),
                      tmp_path / "e2e.ckpt", make_batch(2, image_size=64))
    out = tmp_path / "eval"
    assert evaluate.main([str(ckpt), str(shards / "test-*.tar"), "--out", str(out), "--protocol", "h36m"]) == 0
    assert "3 samples" in capsys.readouterr().out
    data = json.loads((out / "h36m.json").read_text())
    assert set(data["per_action"]) == {"Eating", "Phoning"} and data["skipped"] == {"no pose3d_h36m": 0}
    assert data["joints"] == [n for n in H36M_JOINTS if n not in ("spine", "neck_base")]
    with np.load(out / "predictions.npz") as f:
        pred = dict(zip(f["keys"].tolist(), f["pose3d"]))
    samples = read_all(shards)
    keys = [k for k in pred if samples[k].meta["split"] == "test"]
    pred17, known = to_h36m(np.stack([pred[k] for k in keys]))
    want = h36m_errors(pred17, np.stack([samples[k].pose3d_h36m for k in keys]),
                       [samples[k].meta["action"] for k in keys], known)
    assert data["mpjpe_mm"] == pytest.approx(want["mpjpe_mm"]) and data["pa_mpjpe_mm"] < data["mpjpe_mm"]
    assert "| Mean over actions | 3 |" in (out / "h36m.md").read_text()
