"""Stereo (multi-view) batches and augmentation (issue 21): the batch contract of data/batch.py, every view's 2D
the projection of the device-frame 3D through that view's batch extrinsics and camera after any augmentation,
the rig flip (views swapped, mirrored about the bisector plane of the camera centres), the datamodule's
all-stereo runs and the bad samples of such runs."""

from __future__ import annotations

import io
import json
import zlib

import cv2
import numpy as np
import pytest
import torch

from egopose_pl.camera import (
    Equidistant,
    bisector_reflection,
    to_camera_frame,
    transform_points,
)
from egopose_pl.data import sample as S
from egopose_pl.data.augment import AugmentConfig, FisheyeAugment, RigGeometry, TopdownAugment
from egopose_pl.data.batch import CAMERA_MODEL_IDS
from egopose_pl.data.batching import SampleTransform
from egopose_pl.data.corruption import CorruptionConfig, corrupt_heatmaps
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.heatmaps import HeatmapCodec
from egopose_pl.errors import InputError
from egopose_pl.skeleton import FLIP_PERM, HEATMAP_FLIP_PERM, HEATMAP_TO_POSE, ROOT_IDX

from helpers.stereo import CAMERA, SIZE, STORED, VIEWS, rig, stereo_sample, write_stereo
from helpers.tars import write_tar

FORCED = AugmentConfig(fisheye=FisheyeAugment(rotate_prob=1.0, max_rotate_deg=40.0, flip_prob=1.0, zoom_prob=1.0),
                       topdown=TopdownAugment(scale_prob=1.0, scale_range=(0.8, 1.2), rotate_prob=1.0,
                                              max_rotate_deg=30.0, flip_prob=1.0))












def mono_sample(key: str) -> S.Sample:
    """A valid mono sample of the left view's camera."""
    st = stereo_sample(key)
    view = st.views["left"]
    meta = S.make_meta("mono_unit", "train", CAMERA, frame=0)
    pose = transform_points(np.linalg.inv(st.extrinsics["left"]), st.pose3d.astype(np.float64)).astype(np.float32)
    return S.Sample(key=key, kp2d=view.kp2d, meta=meta, image=view.image, pose3d=pose, image_format="png")


def batch_camera(b: dict, i: int, v: int, size: int = SIZE) -> Equidistant:
    """Row i, view v's size x size model-input camera from the batch's camera vector (an equidistant lens)."""
    assert b["camera_model"][i, v] == CAMERA_MODEL_IDS["equidistant"]
    fx, fy, cx, cy = b["camera"][i, v, :4].tolist()
    return Equidistant(fx=fx, fy=fy, cx=cx, cy=cy, width=size, height=size)


def reprojection_errors(b: dict, size: int = SIZE) -> list[float]:
    """Per row and view: the largest px distance between kp2d and the projection of root3d + pose3d through
    inverse(extrinsics) and the view's camera, over the labelled joints."""
    errors = []
    for i in range(len(b["key"])):
        pose = (b["pose3d"][i] + b["root3d"][i]).double().numpy()
        for v in range(len(b["views"])):
            in_camera = transform_points(np.linalg.inv(b["extrinsics"][i, v].double().numpy()), pose)
            uv = batch_camera(b, i, v, size).project(in_camera[HEATMAP_TO_POSE])
            kp = b["kp2d"][i, v].numpy()
            labelled = kp[:, 2] > 0
            errors.append(float(np.abs(uv - kp[:, :2])[labelled].max()))
    return errors


def build(samples, augment: AugmentConfig | None = None, profile: str = "fisheye", train: bool = False,
          pose_only: bool = False, seed: int = 0) -> dict:
    transform = SampleTransform(HeatmapCodec(SIZE), pose_only, augment, train=train, views=VIEWS)
    builder = transform.batch(len(samples))
    source, rng = SourceConfig("ue", ["unused"], augmentation=profile), np.random.default_rng(seed)
    for sample in samples:
        builder.add(sample, source, 0, rng)
    return builder.build()


# -- the batch contract ------------------------------------------------------------------------------------
def test_stereo_batches_follow_the_contract_and_fill_each_view_as_mono_does():
    samples = [stereo_sample(f"st{i}", i) for i in range(3)]
    b = build(samples)
    assert b["views"] == ["left", "right"] and b["key"] == ["st0", "st1", "st2"]
    assert b["image"].shape == (3, 2, 3, SIZE, SIZE) and b["image"].dtype == torch.uint8
    assert b["image"].flatten(0, 1).is_contiguous(memory_format=torch.channels_last)
    assert b["heatmaps"].shape == (3, 2, 15, 7, 7) and b["heatmaps"].dtype == torch.float32
    assert "input_heatmaps" not in b
    assert b["joint_weight"].shape == (3, 2, 15) and b["kp2d"].shape == (3, 2, 15, 3)
    assert b["camera_model"].shape == (3, 2) and b["camera"].shape == (3, 2, 9)
    assert b["extrinsics"].shape == (3, 2, 4, 4) and b["extrinsics"].dtype == torch.float32
    assert b["pose3d"].shape == (3, 16, 3) and b["root3d"].shape == (3, 3) and b["pose3d_mask"].shape == (3, 16)
    assert b["has_3d"].all() and b["action"].tolist() == [2] * 3 and b["source"].tolist() == [0] * 3
    codec = HeatmapCodec(SIZE)
    for i, sample in enumerate(samples):
        np.testing.assert_allclose(b["root3d"][i].numpy(), sample.pose3d[ROOT_IDX])
        np.testing.assert_allclose(b["pose3d"][i].numpy(), sample.pose3d - sample.pose3d[ROOT_IDX], atol=1e-6)
        for v, name in enumerate(VIEWS):  # no augmentation: every view resized as a mono sample of its camera is
            mono = SampleTransform(codec).batch(1)
            mono.add(S.Sample(key="m", kp2d=sample.views[name].kp2d, meta=S.make_meta("m", "train", CAMERA),
                              image=sample.views[name].image), SourceConfig("m", ["unused"]), 0,
                     np.random.default_rng(0))
            m = mono.build()
            for field in ("image", "heatmaps", "joint_weight", "kp2d", "camera_model", "camera"):
                assert torch.equal(b[field][i, v], m[field][0]), field
            np.testing.assert_allclose(b["extrinsics"][i, v].numpy(), sample.extrinsics[name], atol=1e-7)
    assert max(reprojection_errors(b)) < 0.05


# -- augmentation keeps every view's lens and the 3D consistent ----------------------------------------------
@pytest.mark.parametrize("profile", ["fisheye", "topdown"])
@pytest.mark.parametrize("symmetric", [True, False], ids=["symmetric_rig", "asymmetric_rig"])
@pytest.mark.parametrize("flip_prob", [0.0, 1.0], ids=["no_flip", "flip"])
def test_augmented_stereo_3d_projects_onto_every_views_2d(profile, symmetric, flip_prob):
    fisheye = FisheyeAugment(rotate_prob=1.0, max_rotate_deg=40.0, flip_prob=flip_prob, zoom_prob=1.0)
    topdown = TopdownAugment(scale_prob=1.0, scale_range=(0.8, 1.2), rotate_prob=1.0, flip_prob=flip_prob)
    samples = [stereo_sample(f"st{i}", i, symmetric) for i in range(8)]
    b = build(samples, AugmentConfig(fisheye=fisheye, topdown=topdown), profile, train=True)
    errors = reprojection_errors(b)
    assert len(errors) == 16 and max(errors) < 0.5, errors
    ext = b["extrinsics"].double().numpy()
    rot = ext[..., :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 1, 3, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-6)  # still rotations: a flip's two mirrors cancel
    stored = rig(symmetric)
    for v, name in enumerate(VIEWS):  # the rig's centres stay where they were (a flip swaps them, mirrored)
        np.testing.assert_allclose(ext[:, v, :3, 3], np.broadcast_to(stored[name][:3, 3], (8, 3)), atol=1e-6)
        turned = np.array([np.allclose(ext[i, v, :3, :3], stored[name][:3, :3], atol=1e-4) for i in range(8)])
        assert not turned.any()  # every view's camera turned (each by its own draw)


def test_the_flip_of_a_symmetric_rig_keeps_its_extrinsics_swaps_the_mirrored_views_and_mirrors_the_3d():
    flip_only = AugmentConfig(fisheye=FisheyeAugment(rotate_prob=0.0, flip_prob=1.0, zoom_prob=0.0))
    sample = stereo_sample("sym", 3, symmetric=True)
    transform = SampleTransform(HeatmapCodec(STORED), augment=flip_only, train=True, views=VIEWS)
    builder = transform.batch(1)
    builder.add(sample, SourceConfig("ue", ["unused"]), 0, np.random.default_rng(0))
    b = builder.build()
    stored = rig(symmetric=True)
    for v, (name, other) in enumerate([("left", "right"), ("right", "left")]):
        np.testing.assert_allclose(b["extrinsics"][0, v].numpy(), stored[name], atol=1e-6)  # the rig is its mirror
        image = b["image"][0, v].permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(image, cv2.flip(sample.views[other].image, 1))  # the other view, mirrored
        kp = sample.views[other].kp2d[HEATMAP_FLIP_PERM]  # its left / right joints swapped
        np.testing.assert_allclose(b["kp2d"][0, v, :, 0].numpy(), STORED - 1 - kp[:, 0], atol=1e-4)
        np.testing.assert_allclose(b["kp2d"][0, v, :, 1:].numpy(), kp[:, 1:], atol=1e-4)
    mirrored = sample.pose3d[FLIP_PERM] * [-1, 1, 1]  # the bisector plane is x = 0
    np.testing.assert_allclose((b["pose3d"][0] + b["root3d"][0]).numpy(), mirrored, atol=1e-6)
    assert max(reprojection_errors(b, STORED)) < 0.05


def rig_of(sample: S.Sample) -> RigGeometry:
    return RigGeometry.of(sample.cameras, {v: sample.views[v].kp2d for v in sample.views}, sample.extrinsics,
                          sample.pose3d, np.arange(16) % 5 > 0)


def state(r: RigGeometry, images: dict[str, np.ndarray]) -> list:
    """What a rig hands the batch: per slot its view, kp2d, extrinsics and warped image; the pose and mask."""
    slots = [(name, geo.labels()[0], ext, geo.warp(images[name])) for name, geo, ext in r.slots()]
    return [slots, *r.pose()]


def assert_same(a: list, b: list) -> None:
    for (name_a, kp_a, ext_a, img_a), (name_b, kp_b, ext_b, img_b) in zip(a[0], b[0]):
        assert name_a == name_b
        np.testing.assert_allclose(kp_a, kp_b, atol=1e-4)
        np.testing.assert_allclose(ext_a, ext_b, atol=1e-9)
        assert np.abs(img_a.astype(int) - img_b).max() <= 1  # one bilinear warp each, of the same affine
    np.testing.assert_allclose(a[1], b[1], atol=1e-6)
    np.testing.assert_array_equal(a[2], b[2])


def test_a_flip_twice_returns_the_input():
    sample = stereo_sample("twice", 4)
    images = {v: sample.views[v].image for v in VIEWS}
    plain, twice = rig_of(sample), rig_of(sample)
    twice.flip()
    assert [name for name, _, _ in twice.slots()] == ["right", "left"]
    twice.flip()
    assert_same(state(twice, images), state(plain, images))
    slots, pose, mask = state(plain, images)
    for name, kp, ext, image in slots:  # and that is the stored sample
        np.testing.assert_array_equal(kp, sample.views[name].kp2d)
        np.testing.assert_allclose(ext, sample.extrinsics[name], atol=1e-12)
        np.testing.assert_array_equal(image, sample.views[name].image)
    np.testing.assert_allclose(pose, sample.pose3d, atol=1e-6)
    # after per-view rotations too: turned, flipped twice == turned
    turned, turned_twice = rig_of(sample), rig_of(sample)
    for r in (turned, turned_twice):
        r.views["left"].rotate(0.3)
        r.views["right"].zoom(1.1)
        r.views["right"].rotate(-0.2)
    turned_twice.flip()
    turned_twice.flip()
    assert_same(state(turned_twice, images), state(turned, images))


def test_the_mirror_plane_bisects_the_camera_centres():
    a, b = np.array([-0.06, 0.01, 0.0]), np.array([0.05, -0.01, 0.03])
    m = bisector_reflection(a, b)
    np.testing.assert_allclose(transform_points(m, np.stack([a, b])), np.stack([b, a]), atol=1e-12)
    np.testing.assert_allclose(m @ m, np.eye(4), atol=1e-12)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(-1.0)
    mid = (a + b) / 2 + np.cross(b - a, [0.0, 0.0, 1.0])  # a point of the plane stays
    np.testing.assert_allclose(transform_points(m, mid), mid, atol=1e-12)
    with pytest.raises(ValueError, match="coincide"):
        bisector_reflection(a, a)


def test_to_camera_frame_undoes_the_camera_to_device_transform():
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    camera_to_device = np.eye(4)
    camera_to_device[:3, :3], camera_to_device[:3, 3] = turn, [0.06, 0.0, 0.02]
    in_camera = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]])
    in_device = transform_points(camera_to_device, in_camera)
    np.testing.assert_allclose(in_device[1], [0.06, 0.0, 0.02])  # the camera centre, in the device frame
    np.testing.assert_allclose(to_camera_frame(camera_to_device, in_device), in_camera, atol=1e-12)


def test_a_flip_needs_two_views_and_is_a_bad_sample_otherwise():
    sample = stereo_sample("three", 5)
    sample.views["middle"] = sample.views["left"]
    sample.meta["views"]["middle"] = sample.meta["views"]["left"]
    r = rig_of(sample)
    with pytest.raises(ValueError, match=r"swaps the two views of a stereo rig; this sample has 3 \(left, right, "
                                         r"middle\)"):
        r.flip()
    transform = SampleTransform(HeatmapCodec(SIZE), augment=FORCED, train=True, views=("left", "right", "middle"))
    with pytest.raises(S.SampleError, match=r"<memory>: sample 'three': augmentation: a horizontal flip swaps"):
        transform.batch(1).add(sample, SourceConfig("ue", ["unused"]), 0, np.random.default_rng(0))


# -- the datamodule ------------------------------------------------------------------------------------------


def test_stereo_sources_give_stereo_train_val_and_test_batches(tmp_path):
    shards = write_stereo(tmp_path / "ue")
    source = SourceConfig("ue", [shards])
    dm = EgoPoseDataModule(train_sources=[source], val_sources=[source], test_sources=[source], batch_size=3,
                           num_workers=0, image_size=SIZE, batches_per_epoch=2, shuffle_buffer=2)
    train = list(dm.train_dataloader())
    assert len(train) == 2
    for b in train:  # the default fisheye augmentation: zoom, rotation and flip with their probabilities
        assert b["views"] == ["left", "right"] and b["image"].shape == (3, 2, 3, SIZE, SIZE)
        assert max(reprojection_errors(b)) < 0.5
    for loader in (dm.val_dataloader(), dm.test_dataloader()):
        batches = list(loader)
        assert [k for b in batches for k in b["key"]] == [f"st{i}" for i in range(6)]
        assert all(b["extrinsics"].shape == (3, 2, 4, 4) and max(reprojection_errors(b)) < 0.05 for b in batches)


def test_pose_only_stereo_batches_corrupt_each_view_as_mono_does(tmp_path):
    shards = write_stereo(tmp_path / "ue", images=False)
    source = SourceConfig("ue", [shards])
    dm = EgoPoseDataModule(train_sources=[source], val_sources=[source], batch_size=3, num_workers=0,
                           image_size=SIZE, batches_per_epoch=1, shuffle_buffer=2, pose_only=True)
    b = next(iter(dm.train_dataloader()))
    assert "image" not in b and b["input_heatmaps"].shape == (3, 2, 15, 7, 7) and b["views"] == ["left", "right"]
    assert max(reprojection_errors(b)) < 0.5
    v1, v2 = list(dm.val_dataloader()), list(dm.val_dataloader())
    torch.testing.assert_close(v1[0]["input_heatmaps"], v2[0]["input_heatmaps"])  # seeded by the key
    codec, camera = HeatmapCodec(SIZE), CAMERA.resize(SIZE, SIZE)
    b = v1[0]
    for i, key in enumerate(b["key"]):  # each view's maps: corrupt_heatmaps of its 2D, camera and camera-frame 3D
        rng = np.random.default_rng(zlib.crc32(key.encode()))
        pose = (b["pose3d"][i] + b["root3d"][i]).double().numpy()
        for v in range(2):
            in_camera = transform_points(np.linalg.inv(b["extrinsics"][i, v].double().numpy()), pose)
            want = corrupt_heatmaps(b["kp2d"][i, v].numpy(), camera, in_camera, codec, CorruptionConfig(), rng)
            np.testing.assert_allclose(b["input_heatmaps"][i, v].numpy(), want, atol=1e-6)
    with pytest.raises(InputError, match=r"sources 'ue' have lifter_input: stored, but multi-view \(stereo\) samples "
                                         "hold no heatmaps.npy"):
        EgoPoseDataModule(val_sources=[SourceConfig("ue", [shards], lifter_input="stored")], pose_only=True,
                          num_workers=0, image_size=SIZE).val_dataloader()


def test_stereo_sources_with_other_views_are_refused_naming_them(tmp_path):
    ue = SourceConfig("ue", [write_stereo(tmp_path / "ue", 2)])
    cams = SourceConfig("cams", [write_stereo(tmp_path / "cams", 2, names=("cam0", "cam1"))])
    dm = EgoPoseDataModule(val_sources=[ue, cams], num_workers=0, image_size=SIZE)
    with pytest.raises(InputError, match=r"sources 'ue' \(views left, right\), 'cams' \(views cam0, cam1\) hold "
                                         "different views"):
        dm.val_dataloader()


# -- bad samples of a stereo run ---------------------------------------------------------------------------
def _reordered(raw: dict) -> dict:
    """The raw sample with its json listing the views right, left."""
    meta = json.loads(raw["json"])
    meta["views"] = {"right": meta["views"]["right"], "left": meta["views"]["left"]}
    return {**raw, "json": json.dumps(meta).encode()}


def _nan_kp2d(raw: dict) -> dict:
    kp = np.load(io.BytesIO(raw["left.kp2d.npy"]))
    kp[3, 0] = np.nan
    return {**raw, "left.kp2d.npy": S.npy_bytes(kp)}


BAD = {  # key -> (members, the reason named)
    "mono": (lambda: S.encode(mono_sample("mono")),
             r"a mono sample: these batches hold multi-view samples \(views left, right\)"),
    "cams": (lambda: S.encode(stereo_sample("cams", names=("cam0", "cam1"))),
             r"views cam0, cam1: these batches hold views left, right, in this order"),
    "order": (lambda: _reordered(S.encode(stereo_sample("order"))),
              r"views right, left: these batches hold views left, right, in this order"),
    "nan": (lambda: _nan_kp2d(S.encode(stereo_sample("nan"))), r"left.kp2d.npy has non-finite values"),
    "noleft": (lambda: {k: v for k, v in S.encode(stereo_sample("noleft")).items() if k != "left.png"},
               r"missing left.jpg or left.png"),
    "noimage": (lambda: S.encode(stereo_sample("noimage", images=False)),
                r"no image \(a pose-only sample; set pose_only=True\)"),
}


@pytest.fixture(scope="module")
def bad_shards(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("bad_stereo")
    good = [S.encode(stereo_sample(f"good{i}", i)) for i in range(2)]
    out = {}
    for key, (members, _) in BAD.items():
        (d / key).mkdir()
        out[key] = write_tar(d / key / "train-000000.tar", [good[0], {**members(), "__key__": key}, good[1]])
    return out


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_sample_of_a_stereo_run_is_skipped_in_training_and_named_in_validation(bad_shards, case):
    source = SourceConfig("ue", [str(bad_shards[case])])
    dm = EgoPoseDataModule(train_sources=[source], val_sources=[source], batch_size=2, num_workers=0, image_size=SIZE,
                           batches_per_epoch=2, shuffle_buffer=1)
    with pytest.warns(RuntimeWarning, match=rf"train-000000\.tar: sample '{case}': {BAD[case][1]}"):
        keys = [k for b in dm.train_dataloader() for k in b["key"]]
    assert set(keys) == {"good0", "good1"} and dm.skipped["ue"] >= 1
    with pytest.raises(S.SampleError, match=rf"{case}/train-000000\.tar: sample '{case}': {BAD[case][1]}"):
        list(dm.val_dataloader())


# -- one view of a stereo source as mono samples -----------------------------------------------------------
def test_one_view_is_the_mono_sample_of_that_camera():
    st = stereo_sample("st0", 3)
    st.pelvis3d = st.pose3d[ROOT_IDX] + np.float32([0.0, 0.5, 0.0])
    for name in VIEWS:
        mono = st.one_view(name)
        to_camera = np.linalg.inv(st.extrinsics[name])
        assert mono.views == {} and "views" not in mono.meta and mono.meta["view"] == name
        assert mono.camera == CAMERA and mono.kp2d is st.views[name].kp2d and mono.image is st.views[name].image
        np.testing.assert_allclose(mono.pose3d, transform_points(to_camera, st.pose3d.astype(np.float64)), atol=1e-6)
        np.testing.assert_allclose(mono.pelvis3d, transform_points(to_camera, st.pelvis3d.astype(np.float64)),
                                   atol=1e-6)
        uv = CAMERA.project(mono.pose3d[HEATMAP_TO_POSE].astype(np.float64))  # the view's 2D is the mono 3D's
        np.testing.assert_allclose(uv, mono.kp2d[:, :2], atol=1e-3)
    with pytest.raises(ValueError, match="no view 'middle'.*left, right"):
        st.one_view("middle")


def test_a_source_reading_one_view_gives_mono_batches_of_that_view(tmp_path):
    shards = write_stereo(tmp_path / "ue")
    dm = EgoPoseDataModule(test_sources=[SourceConfig("ue", [shards], view="right")], batch_size=3, num_workers=0,
                           image_size=SIZE)
    batches = list(dm.test_dataloader())
    assert [k for b in batches for k in b["key"]] == [f"st{i}" for i in range(6)]
    first = batches[0]
    assert "views" not in first and first["image"].shape == (3, 3, SIZE, SIZE) and first["kp2d"].shape == (3, 15, 3)
    mono = SampleTransform(HeatmapCodec(SIZE)).batch(1)
    mono.add(stereo_sample("st0", 0).one_view("right"), SourceConfig("m", ["unused"]), 0, np.random.default_rng(0))
    expected = mono.build()
    for key in ("kp2d", "pose3d", "root3d", "camera", "image"):
        torch.testing.assert_close(first[key][:1], expected[key], msg=key)
    # a mono sample in a source that reads a view is a bad sample naming the source and the view
    builder = SampleTransform(HeatmapCodec(SIZE)).batch(1)
    with pytest.raises(S.SampleError, match="source 'ue' reads view 'right': no view 'right'.*mono sample"):
        builder.add(mono_sample("m0"), SourceConfig("ue", ["unused"], view="right"), 0, np.random.default_rng(0))
