"""Multi-view (stereo) samples in the shard schema: members per view, per-view camera and extrinsics in the json,
3D in the device frame; `data check` naming shard, key and member; the datamodule refusing them mixed with mono
ones (their batches: tests/unit/test_stereo_batches.py)."""

from __future__ import annotations

import json
import re
import tarfile

import cv2
import numpy as np
import pytest

from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.data import sample as S
from egopose_pl.data.check import check_shards
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.shards import iter_raw_samples
from egopose_pl.data.tar import TarWriter
from egopose_pl.errors import InputError
from egopose_pl.skeleton import HEATMAP_TO_POSE

from helpers.cli import egopose

CAMERA = synthetic_equidistant_camera(64, 190.0)
BASELINE = 0.12  # m between the two cameras


def extrinsics(x: float, yaw: float = 0.0) -> np.ndarray:
    """(4, 4) camera -> device: the camera at (x, 0, 0) in the device frame, turned by `yaw` about y."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    m[0, 3] = x
    return m


def stereo_sample(key="st0", seed=0, with_images=True) -> S.Sample:
    """Two equidistant 64 px views 12 cm apart (the right one turned 5 deg), 3D in the device frame, each view's
    kp2d the projection of the 3D moved into that camera."""
    rng = np.random.default_rng(seed)
    pose = (rng.normal(0, 0.2, (16, 3)) + [0, 0.3, 0.6]).astype(np.float32)
    views, rigs = {}, {"left": extrinsics(-BASELINE / 2), "right": extrinsics(BASELINE / 2, np.radians(5))}
    for name, ext in rigs.items():
        in_cam = (pose.astype(np.float64) - ext[:3, 3]) @ ext[:3, :3]  # R^T (p - t)
        kp = np.concatenate([CAMERA.project(in_cam[HEATMAP_TO_POSE]), np.full((15, 1), 2.0)], 1).astype(np.float32)
        image = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) if with_images else None
        views[name] = S.View(kp2d=kp, image=image, image_format="png")
    meta = S.make_meta("stereo_unit", "train", None, subject="s", sequence="q", frame=seed, action="walking",
                       views=S.views_meta({name: (CAMERA, ext) for name, ext in rigs.items()}))
    return S.Sample(key=key, kp2d=None, meta=meta, pose3d=pose, pelvis3d=pose[8:13:4].mean(0), views=views)


def test_stereo_round_trip_is_exact_and_members_are_named_per_view(tmp_path):
    s = stereo_sample()
    raw = S.encode(s)
    assert sorted(k for k in raw if k != "__key__") == ["json", "left.kp2d.npy", "left.png", "pelvis3d.npy",
                                                        "pose3d.npy", "right.kp2d.npy", "right.png"]
    with ShardWriter(tmp_path, "train") as w:
        w.write(s)
    with tarfile.open(tmp_path / "train-000000.tar") as tar:
        assert "st0.left.png" in tar.getnames() and "st0.right.kp2d.npy" in tar.getnames()
    back = S.decode(next(iter_raw_samples(str(tmp_path / "train-000000.tar"))))
    assert back.kp2d is None and back.image is None and list(back.views) == ["left", "right"]
    for name in ("left", "right"):
        assert np.array_equal(back.views[name].kp2d, s.views[name].kp2d)
        assert np.array_equal(back.views[name].image, s.views[name].image)  # png is lossless
        assert back.cameras[name] == CAMERA
        np.testing.assert_array_equal(back.extrinsics[name], s.extrinsics[name])
    assert np.array_equal(back.pose3d, s.pose3d) and np.array_equal(back.pelvis3d, s.pelvis3d)
    assert back.extra["has_image"] is True
    with pytest.raises(ValueError, match="multi-view .*one camera per view"):
        _ = back.camera
    # each view's 2D is its camera's projection of the device-frame 3D moved into that camera
    for name, ext in back.extrinsics.items():
        in_cam = (back.pose3d.astype(np.float64) - ext[:3, 3]) @ ext[:3, :3]
        np.testing.assert_allclose(back.cameras[name].project(in_cam[HEATMAP_TO_POSE]), back.views[name].kp2d[:, :2],
                                   atol=1e-3)
    pose_only = S.decode(S.encode(stereo_sample(with_images=False)))
    assert all(v.image is None for v in pose_only.views.values()) and pose_only.extra["has_image"] is False


def _views(s):
    return s.meta["views"]


@pytest.mark.parametrize("mutate,message", [
    (lambda s: setattr(s.views["left"], "kp2d", s.views["left"].kp2d[:14]), r"left.kp2d.npy must be float32 \(15, 3\)"),
    (lambda s: s.views["right"].kp2d.__setitem__((2, 2), 3), "right.kp2d.npy visibility must be 0, 1 or 2"),
    (lambda s: setattr(s.views["right"], "image", s.views["right"].image[:, :32]),
     "right image is 32x64 but the camera says 64x64"),
    (lambda s: setattr(s.views["right"], "image", None), r"only views \['left'\] have an image"),
    (lambda s: s.views.pop("right"), r"views \['left'\] but the json lists \['left', 'right'\]"),
    (lambda s: setattr(s, "kp2d", s.views["left"].kp2d), r"per view: it has \['kp2d.npy'\] of its own"),
    (lambda s: _views(s)["left"]["extrinsics"][0].__setitem__(0, 1.1), "'left' 'extrinsics': the 3 x 3 part is not a "
                                                                        "rotation"),
    (lambda s: _views(s)["left"]["extrinsics"][0].__setitem__(3, -6.0), "6 m from the device origin.*not metres"),
    (lambda s: _views(s)["right"]["extrinsics"][3].__setitem__(0, 0.5), "the last row must be"),
    (lambda s: _views(s)["right"].__setitem__("extrinsics", [[1, 0, 0], [0, 1, 0]]), "4 rows of 4 finite numbers"),
    (lambda s: _views(s)["right"]["extrinsics"][1].__setitem__(1, float("nan")), "4 rows of 4 finite numbers"),
    (lambda s: _views(s)["right"].pop("extrinsics"), r"'right' must be an object with 'camera' and 'extrinsics'"),
    (lambda s: _views(s).pop("right"), "at least 2 views"),
    (lambda s: _views(s).__setitem__("pose3d", _views(s).pop("right")), "view name 'pose3d' must be"),
    (lambda s: s.meta.__setitem__("camera", CAMERA.to_dict()), "both 'camera' and 'views'"),
    (lambda s: _views(s)["left"]["camera"].__setitem__("width", -3), "'left' 'camera'.*positive integers"),
    (lambda s: setattr(s, "pelvis3d", np.zeros(4, np.float32)), r"pelvis3d.npy must be float32 \(3,\)"),
])
def test_stereo_validation_names_the_member(mutate, message):
    s = stereo_sample()
    mutate(s)
    with pytest.raises(S.SampleError, match=message):
        S.validate(s, "shard.tar")


def _bad_members():
    """Raw stereo samples with one defect each, by key -> the reason data check must give."""
    good = S.encode(stereo_sample("fine"))
    rotated = json.loads(good["json"])
    rotated["views"]["right"]["extrinsics"][0][1] = 0.3
    big = S.encode(stereo_sample("big"))
    big["left.png"] = cv2.imencode(".png", np.zeros((32, 32, 3), np.uint8))[1].tobytes()
    mono_json = S.encode(stereo_sample("monojson"))
    meta = json.loads(mono_json["json"])
    meta.pop("views")
    meta["camera"] = CAMERA.to_dict()
    return {
        "fine": (good, None),
        "noright": ({k: v for k, v in S.encode(stereo_sample("noright")).items() if k != "right.kp2d.npy"},
                    "missing right.kp2d.npy"),
        "noimage": ({k: v for k, v in S.encode(stereo_sample("noimage")).items() if k != "left.png"},
                    r"missing left.jpg or left.png \(views \['right'\] have an image"),
        "shape": ({**S.encode(stereo_sample("shape")), "right.kp2d.npy": S.npy_bytes(np.zeros((16, 3), np.float32))},
                  r"right.kp2d.npy must be float32 \(15, 3\), got float32 \(16, 3\)"),
        "big": (big, "left.png is 32x32 but the camera says 64x64"),
        "rotated": ({**S.encode(stereo_sample("rotated")), "json": json.dumps(rotated).encode()},
                    "json 'views' 'right' 'extrinsics': the 3 x 3 part is not a rotation"),
        "stray": ({**S.encode(stereo_sample("stray")), "middle.kp2d.npy": good["left.kp2d.npy"]},
                  r"unexpected members \['middle.kp2d.npy'\] \(views the json does not list"),
        "monojson": ({**mono_json, "json": json.dumps(meta).encode()},
                     r"unexpected members .*left.kp2d.npy.* \(view members, but the json lists no 'views'\)"),
    }


def test_data_check_names_shard_key_and_member_of_bad_stereo_samples(tmp_path):
    cases = _bad_members()
    tar = TarWriter(tmp_path / "stereo.tar")
    for key, (raw, _) in cases.items():
        tar.add(key, raw)
    tar.close()
    report = check_shards([str(tmp_path / "stereo.tar")], progress=False)
    assert report.samples == 1 and report.by_source == {"stereo_unit": 1}
    reasons = {e["key"]: e["reason"] for e in report.errors}
    assert all(e["shard"] == str(tmp_path / "stereo.tar") for e in report.errors)
    assert set(reasons) == {k for k, (_, why) in cases.items() if why}
    for key, (_, why) in cases.items():
        if why:
            assert re.search(why, reasons[key]), (key, reasons[key])
    done = egopose("data", "check", str(tmp_path / "stereo.tar"), cwd=tmp_path)
    assert done.returncode == 1 and "stereo.tar noright: missing right.kp2d.npy" in done.stdout, done.stdout


def test_datamodule_refuses_stereo_sources_mixed_with_mono_ones_naming_them(tmp_path, make_fisheye_shards):
    from egopose_pl.data.datamodule import EgoPoseDataModule
    from egopose_pl.data.sources import SourceConfig

    mono, _ = make_fisheye_shards("mono")
    with ShardWriter(tmp_path / "stereo", "train") as w:
        for i in range(3):
            w.write(stereo_sample(f"st{i}", i))
    stereo = SourceConfig("ue", [str(tmp_path / "stereo")])
    dm = EgoPoseDataModule(train_sources=[SourceConfig("xr", mono), stereo], batch_size=2, num_workers=0,
                           image_size=64)
    with pytest.raises(InputError, match=r"sources 'ue' \(views left, right\) hold multi-view \(stereo\) samples "
                                         r"and sources 'xr' mono ones: one run reads one kind"):
        dm.train_dataloader()
    dm = EgoPoseDataModule(val_sources=[stereo, SourceConfig("xr", mono)], batch_size=2, num_workers=0, image_size=64)
    with pytest.raises(InputError, match=r"sources 'ue' \(views left, right\) hold multi-view .* and sources 'xr' "):
        dm.val_dataloader()
    batch = next(iter(EgoPoseDataModule(val_sources=[SourceConfig("xr", mono)], batch_size=2, num_workers=0,
                                        image_size=64).val_dataloader()))
    assert batch["image"].shape == (2, 3, 64, 64) and "views" not in batch  # mono sources alone load as before
    batch = next(iter(EgoPoseDataModule(val_sources=[stereo], batch_size=2, num_workers=0,
                                        image_size=64).val_dataloader()))
    assert batch["image"].shape == (2, 2, 3, 64, 64) and batch["views"] == ["left", "right"]  # stereo alone too


def test_a_stereo_sample_inside_a_mono_source_is_a_bad_sample_named_by_shard_and_key(tmp_path, make_fisheye_shards):
    from egopose_pl.data.datamodule import EgoPoseDataModule
    from egopose_pl.data.sample import SampleError
    from egopose_pl.data.sources import SourceConfig

    mono, keys = make_fisheye_shards("mono", n_shards=1, per_shard=2)
    with ShardWriter(tmp_path / "mono", "zz") as w:  # sorts after the mono shard: its first sample stays mono
        w.write(stereo_sample("st9"))
    dm = EgoPoseDataModule(val_sources=[SourceConfig("xr", [str(tmp_path / "mono")])], batch_size=4, num_workers=0,
                           image_size=64)
    with pytest.raises(SampleError, match=r"zz-000000.tar: sample 'st9': a multi-view sample \(views left, right\)"):
        list(dm.val_dataloader())
