"""Augmentation keeps image, 2D, 3D and camera consistent (data/augment.py)."""

from __future__ import annotations

import json
import math
from typing import get_args

import numpy as np
import pytest
import torch

from egopose_pl.camera import Pinhole, synthetic_equidistant_camera, xr_egopose_camera
from egopose_pl.data.augment import (
    LUMA,
    PROFILES,
    AugmentConfig,
    FisheyeAugment,
    Geometry,
    Photometric,
    PhotometricAugment,
    Profile,
    ProfileName,
    TopdownAugment,
    fisheye_geometry,
    pixel_transforms,
    tint_matrix,
    topdown_geometry,
)
from egopose_pl.data.batch import normalise_images
from egopose_pl.skeleton import HEATMAP_FLIP_PERM, HEATMAP_JOINTS, HEATMAP_TO_POSE, JOINTS

from helpers.cli import egopose
from helpers.ocam_calibrations import MPI, ocam

ALWAYS = FisheyeAugment(rotate_prob=1.0, max_rotate_deg=45.0, flip_prob=0.5, zoom_prob=1.0, zoom_range=(0.9, 1.1))


def random_pose(rng, max_deg=65.0):
    """(16, 3) camera-frame points inside a cone of max_deg off the optical axis, 0.2-1.5 m away."""
    theta = rng.uniform(0, math.radians(max_deg), 16)
    phi = rng.uniform(0, 2 * math.pi, 16)
    d = rng.uniform(0.2, 1.5, 16)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1) * d[:, None]


def labels_for(camera, pose):
    uv = camera.project(pose[HEATMAP_TO_POSE])
    return np.concatenate([uv, np.full((15, 1), 2.0)], -1).astype(np.float32)


@pytest.mark.parametrize("camera", [xr_egopose_camera(800, 368), synthetic_equidistant_camera(256),
                                    ocam(MPI).crop(128, 0, 1024, 1024).resize(256, 256)],
                         ids=["kannala_brandt_368", "equidistant_256", "ocam_mpi_256"])
def test_fisheye_augmented_3d_projects_to_augmented_2d(camera):
    rng = np.random.default_rng(0)
    flips = 0
    for trial in range(60):
        pose = random_pose(rng)
        geo = Geometry(camera, labels_for(camera, pose), pose.astype(np.float32))
        fisheye_geometry(geo, ALWAYS, rng)
        flips += geo.flipped
        kp, pose_aug, _ = geo.labels()
        reprojected = geo.camera.project(pose_aug.astype(np.float64)[HEATMAP_TO_POSE])
        err = np.abs(reprojected - kp[:, :2]).max()
        assert err < 0.5, f"trial {trial}: {err:.3f} px"
        assert geo.camera.cx == pytest.approx(camera.cx if not geo.flipped else camera.width - 1 - camera.cx)
    assert 10 < flips < 50  # both branches exercised


def test_resize_then_fisheye_stays_consistent():
    rng = np.random.default_rng(1)
    camera = synthetic_equidistant_camera(200)
    for _ in range(10):
        pose = random_pose(rng)
        geo = Geometry(camera, labels_for(camera, pose), pose.astype(np.float32))
        geo.resize(96, 96)
        fisheye_geometry(geo, ALWAYS, rng)
        kp, pose_aug, _ = geo.labels()
        assert (geo.camera.width, geo.camera.height) == (96, 96)
        assert np.abs(geo.camera.project(pose_aug.astype(np.float64)[HEATMAP_TO_POSE]) - kp[:, :2]).max() < 0.5


def test_flip_swaps_left_and_right_labels():
    camera = xr_egopose_camera(800, 368)
    pose = random_pose(np.random.default_rng(2))
    kp = labels_for(camera, pose)
    geo = Geometry(camera, kp, pose.astype(np.float32), np.arange(16) % 3 > 0)
    geo.flip()
    kp_f, pose_f, mask_f = geo.labels()
    lh, rh = HEATMAP_JOINTS.index("LeftHand"), HEATMAP_JOINTS.index("RightHand")
    assert kp_f[lh, 0] == pytest.approx(camera.width - 1 - kp[rh, 0], abs=1e-3)
    assert kp_f[lh, 1] == pytest.approx(kp[rh, 1], abs=1e-3)
    j_lh, j_rh = JOINTS.index("LeftHand"), JOINTS.index("RightHand")
    np.testing.assert_allclose(pose_f[j_lh], pose[j_rh] * [-1, 1, 1], atol=1e-6)
    assert mask_f[j_lh] == (j_rh % 3 > 0) and mask_f[j_rh] == (j_lh % 3 > 0)


def _dot_position(image):
    """Intensity-weighted centre of the bright pixels."""
    w = image[..., 0].astype(np.float64)
    w = np.where(w > 0.3 * w.max(), w, 0)
    yy, xx = np.mgrid[: image.shape[0], : image.shape[1]]
    return np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()


@pytest.mark.parametrize("profile", ["fisheye", "topdown"])
def test_image_content_moves_with_the_labels(profile):
    rng = np.random.default_rng(3)
    camera = xr_egopose_camera(800, 160)
    joint = HEATMAP_JOINTS.index("LeftHand")
    checked = 0
    for _ in range(12):
        pose = random_pose(rng, 55.0)
        kp = labels_for(camera, pose)
        u, v = kp[joint, :2]
        if not (12 < u < 148 and 12 < v < 148):
            continue
        image = np.zeros((160, 160, 3), np.uint8)
        yy, xx = np.mgrid[:160, :160]
        image[np.hypot(xx - u, yy - v) <= 2.5] = 255
        geo = Geometry(camera, kp, pose.astype(np.float32))
        if profile == "fisheye":
            fisheye_geometry(geo, ALWAYS, rng)
        else:
            topdown_geometry(geo, TopdownAugment(1.0, (0.8, 1.2), 1.0, 30.0, 0.5), rng)
        kp_aug, _, _ = geo.labels()
        target = kp_aug[HEATMAP_FLIP_PERM[joint] if geo.flipped else joint, :2]
        if not (5 < target[0] < 155 and 5 < target[1] < 155):
            continue
        warped = geo.warp(image)
        assert warped.shape == (160, 160, 3)
        np.testing.assert_allclose(_dot_position(warped), target, atol=0.5)
        checked += 1
    assert checked >= 5


def test_profiles_table_covers_every_source_augmentation_and_applies_its_geometry():
    assert set(PROFILES) == set(get_args(ProfileName))
    assert PROFILES["none"] == Profile(geometry=None, photometric=False, keep_black=False)
    assert PROFILES["fisheye"].photometric and PROFILES["fisheye"].keep_black
    assert PROFILES["topdown"].photometric and not PROFILES["topdown"].keep_black
    camera = xr_egopose_camera(800, 160)
    pose = random_pose(np.random.default_rng(0)).astype(np.float32)
    augment = AugmentConfig(fisheye=ALWAYS, topdown=TopdownAugment(1.0, (0.8, 1.2), 1.0, 30.0, 0.5))
    for name, geometry, cfg in (("fisheye", fisheye_geometry, augment.fisheye),
                                ("topdown", topdown_geometry, augment.topdown)):
        by_table, direct = (Geometry(camera, labels_for(camera, pose), pose),
                            Geometry(camera, labels_for(camera, pose), pose))
        PROFILES[name].geometry(by_table, augment, np.random.default_rng(1))
        geometry(direct, cfg, np.random.default_rng(1))
        np.testing.assert_array_equal(by_table.affine, direct.affine)
        assert not np.allclose(by_table.affine, np.eye(3))


def test_topdown_keeps_a_pinhole_camera_consistent():
    rng = np.random.default_rng(4)
    camera = Pinhole(fx=150.0, fy=150.0, cx=70.0, cy=60.0, width=128, height=128, k=(-0.1, 0.01, 0.0))
    cfg = TopdownAugment(1.0, (0.75, 1.25), 1.0, 30.0, 0.5)
    for _ in range(30):
        pose = rng.uniform([-0.4, -0.4, 1.5], [0.4, 0.4, 3.0], (16, 3))
        geo = Geometry(camera, labels_for(camera, pose), pose.astype(np.float32))
        topdown_geometry(geo, cfg, rng)
        kp, pose_aug, _ = geo.labels()
        assert np.abs(geo.camera.project(pose_aug.astype(np.float64)[HEATMAP_TO_POSE]) - kp[:, :2]).max() < 0.05
        centre = geo.affine[:2, :2] @ [63.5, 63.5] + geo.affine[:2, 2]
        np.testing.assert_allclose(centre, [63.5, 63.5], atol=1e-6)  # about the image centre


def test_unlabelled_joints_stay_unlabelled():
    camera = xr_egopose_camera(800, 368)
    pose = random_pose(np.random.default_rng(5))
    kp = labels_for(camera, pose)
    kp[3] = 0
    geo = Geometry(camera, kp, pose.astype(np.float32))
    geo.rotate(0.3)
    geo.zoom(1.05)
    out, _, _ = geo.labels()
    assert out[3].tolist() == [0, 0, 0] and (out[np.arange(15) != 3, 2] == 2).all()


def circle_image(size=96):
    yy, xx = np.mgrid[:size, :size]
    inside = np.hypot(xx - 47.5, yy - 47.5) < 40
    image = np.zeros((size, size, 3), np.uint8)
    image[inside] = (120, 90, 60)
    image[40:44, 40:44] = (0, 0, 200)  # dark in two channels only: not part of the black area
    return image, inside


def test_photometric_keeps_the_black_image_circle_and_is_seeded():
    image, inside = circle_image()
    cfg = PhotometricAugment(color_prob=1.0, tint_prob=1.0, noise_prob=1.0, noise_std=(0.05, 0.05), blur_prob=1.0,
                             jpeg_prob=1.0)
    out = Photometric(cfg, seed=0)(image.copy(), np.random.default_rng(0), keep_black=True)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert (out[~inside] == 0).all()
    assert (out[40:44, 40:44, 0] > 0).any()
    assert np.abs(out[inside].astype(int) - image[inside]).mean() > 1.0
    free = Photometric(cfg, seed=0)(image.copy(), np.random.default_rng(0), keep_black=False)
    assert (free[~inside] > 0).any()  # the noise and blur do reach the outside without the mask
    again = Photometric(cfg, seed=0)(image.copy(), np.random.default_rng(0), keep_black=True)
    np.testing.assert_array_equal(again, out)  # seeded
    other = Photometric(cfg, seed=1)(image.copy(), np.random.default_rng(0), keep_black=True)
    assert not np.array_equal(other, out)


def test_photometric_changes_the_image_in_place_and_tone_and_tint_keep_black_black():
    image, inside = circle_image()
    work = image.copy()
    cfg = PhotometricAugment(color_prob=1.0, tint_prob=1.0, noise_prob=0, blur_prob=0, jpeg_prob=0)
    out = Photometric(cfg, seed=3)(work, np.random.default_rng(0), keep_black=False)
    assert out is work and not np.array_equal(work, image)
    assert (work[~inside] == 0).all()  # no mask needed: both parts map 0 to 0
    nothing = PhotometricAugment(color_prob=0, tint_prob=0, noise_prob=0, blur_prob=0, jpeg_prob=0)
    np.testing.assert_array_equal(Photometric(nothing, seed=0)(image.copy(), np.random.default_rng(0)), image)


def test_tint_matrix_keeps_grey_axis_and_luma():
    np.testing.assert_allclose(tint_matrix(np.ones(3), 0.0, 1.0), np.eye(3), atol=1e-12)
    hue = tint_matrix(np.ones(3), math.radians(30), 1.0)
    np.testing.assert_allclose(hue @ np.ones(3), np.ones(3), atol=1e-12)  # greys stay grey under a hue rotation
    np.testing.assert_allclose(hue @ hue.T, np.eye(3), atol=1e-12)  # a rotation
    third = tint_matrix(np.ones(3), math.radians(120), 1.0)  # a third of a turn about grey: R -> G -> B -> R
    np.testing.assert_allclose(third @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(tint_matrix(np.ones(3), 0.0, 0.0) @ [0.9, 0.2, 0.1], np.full(3, LUMA @ [0.9, 0.2, 0.1]))
    sat = tint_matrix(np.ones(3), 0.0, 1.3)
    rgb = np.array([0.2, 0.5, 0.7])
    assert LUMA @ (sat @ rgb) == pytest.approx(LUMA @ rgb)  # saturation keeps luma
    np.testing.assert_allclose(tint_matrix(np.array([1.1, 1.0, 0.9]), 0.0, 1.0), np.diag([1.1, 1.0, 0.9]))


def test_noise_has_the_drawn_strength():
    flat = np.full((128, 128, 3), 128, np.uint8)
    cfg = PhotometricAugment(color_prob=0, tint_prob=0, noise_prob=1.0, noise_std=(0.02, 0.02), blur_prob=0,
                             jpeg_prob=0)
    photometric = Photometric(cfg, seed=0)
    first = photometric(flat.copy(), np.random.default_rng(0)).astype(float) - 128
    second = photometric(flat.copy(), np.random.default_rng(1)).astype(float) - 128
    # half-resolution noise upsampled bilinearly: per-pixel std between 0.5 and 1 times the drawn 0.02 * 255
    assert 0.5 * 5.1 < first.std() < 1.05 * 5.1 and abs(first.mean()) < 0.5
    assert not np.array_equal(first, second)  # a different window of the bank each call


def test_flip_only_and_identity_warps_equal_the_general_warp():
    import cv2

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    camera = synthetic_equidistant_camera(64)
    kp = np.zeros((15, 3), np.float32)
    geo = Geometry(camera, kp)
    assert geo.warp(image) is image
    out = np.zeros_like(image)
    assert geo.warp(image, out=out) is out and np.array_equal(out, image)
    geo.flip()
    general = cv2.warpAffine(image, geo.affine[:2], (64, 64), flags=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(geo.warp(image), general)
    assert np.array_equal(geo.warp(image, out=out), general) and np.array_equal(out, general)
    geo.rotate(0.2)
    np.testing.assert_array_equal(geo.warp(image, out=out), cv2.warpAffine(image, geo.affine[:2], (64, 64),
                                                                            flags=cv2.INTER_LINEAR))


def test_device_normalisation_uses_imagenet_statistics():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (2, 8, 10, 3), dtype=np.uint8)
    channels_last = torch.from_numpy(image).permute(0, 3, 1, 2)  # as the loaders deliver it
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    normalised = normalise_images(channels_last)
    assert normalised.dtype == torch.float32 and normalised.shape == (2, 3, 8, 10)
    np.testing.assert_allclose(normalised.numpy(), (image.transpose(0, 3, 1, 2) / 255.0 - np.array(mean)[:, None, None])
                               / np.array(std)[:, None, None], atol=1e-5)
    assert normalise_images(normalised) is normalised  # float: already normalised
    with pytest.raises(ValueError, match="uint8"):
        normalise_images(torch.zeros(1, 4, 8, 8, dtype=torch.uint8))


def test_a_lens_with_tangential_distortion_is_not_rotated_but_still_scaled_and_flipped():
    rng = np.random.default_rng(6)
    camera = Pinhole(fx=150.0, fy=150.0, cx=64.0, cy=64.0, width=128, height=128, k=(-0.1, 0.0, 0.0), p=(1e-3, -2e-3))
    scaled = 0
    for _ in range(20):
        pose = rng.uniform([-0.4, -0.4, 1.5], [0.4, 0.4, 3.0], (16, 3))
        geo = Geometry(camera, labels_for(camera, pose), pose.astype(np.float32))
        topdown_geometry(geo, TopdownAugment(1.0, (0.8, 1.2), 1.0, 30.0, 0.5), rng)
        assert abs(geo.affine[0, 1]) < 1e-12  # no rotation
        scaled += geo.camera.fx != camera.fx
        kp, pose_aug, _ = geo.labels()
        assert np.abs(geo.camera.project(pose_aug.astype(np.float64)[HEATMAP_TO_POSE]) - kp[:, :2]).max() < 0.05
    assert scaled > 10


# -- albumentations pixel transforms from the config ------------------------------------------------
ALBU_YAML = """
data:
  train_sources: [{name: ego, shards: ["%s"]}]
  batch_size: 4
  num_workers: 0
  image_size: 64
  shuffle_buffer: 4
  augment:
    photometric: {color_prob: 0, tint_prob: 0, noise_prob: 0, blur_prob: 0, jpeg_prob: 0}
    albumentations:
      - {class_path: albumentations.CLAHE, init_args: {p: 1.0}}
      - {__class_fullname__: GaussNoise, p: 1.0, std_range: [0.1, 0.2]}
"""


def _datamodule_from_yaml(text: str):
    from jsonargparse import ArgumentParser

    from egopose_pl.data.datamodule import EgoPoseDataModule

    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(EgoPoseDataModule, "data")
    return parser.instantiate(parser.parse_string(text)).data


def test_albumentations_from_yaml_change_pixels_only_inside_the_image_circle(make_fisheye_shards):
    """CLAHE (class_path form) and GaussNoise (albumentations' serialised form) after the lens-aware warp (the
    built-in set off, so the batch without them is the warped image): the same batch, labels and geometry, except
    for pixels inside the image circle; the black outside stays black although the noise would lift it (shown
    without the mask)."""
    import dataclasses

    paths, _ = make_fisheye_shards(n_shards=2, per_shard=4)
    pattern = paths[0].replace("000000", "{000000..000001}")
    dm = _datamodule_from_yaml(ALBU_YAML % pattern)
    assert [type(t).__name__ for t in pixel_transforms(dm.augment.albumentations)] == ["CLAHE", "GaussNoise"]
    plain = _datamodule_from_yaml(ALBU_YAML.split("    albumentations:")[0] % pattern)
    got, want = next(iter(dm.train_dataset(rank=0))), next(iter(plain.train_dataset(rank=0)))
    assert got["key"] == want["key"] and torch.equal(got["kp2d"], want["kp2d"])
    image, base = got["image"].numpy(), want["image"].numpy()
    outside = (base <= 3).all(axis=1, keepdims=True).repeat(3, axis=1)  # (B, 3, S, S): the black area
    assert outside.mean() > 0.1 and (image[outside] == 0).all()
    assert np.abs(image[~outside].astype(int) - base[~outside]).mean() > 2.0
    again = next(iter(dm.train_dataset(rank=0)))["image"]
    assert torch.equal(again, got["image"])  # seeded: the same pass gives the same pixels
    circle, inside = circle_image()
    cfg = dataclasses.replace(PhotometricAugment(), color_prob=0, tint_prob=0, noise_prob=0, blur_prob=0, jpeg_prob=0)
    free = Photometric(cfg, 0, dm.augment.albumentations)(circle.copy(), np.random.default_rng(0), keep_black=False)
    assert (free[~inside] > 0).any()  # without the mask the noise reaches the outside


@pytest.mark.parametrize("spec,name", [
    ({"class_path": "albumentations.HorizontalFlip"}, "HorizontalFlip"),
    ({"__class_fullname__": "Rotate", "p": 0.5, "limit": [-10, 10]}, "Rotate"),
    ({"__version__": "2.0.8", "transform": {"__class_fullname__": "OneOf", "p": 1.0, "transforms": [
        {"__class_fullname__": "CLAHE", "p": 1.0}, {"__class_fullname__": "Affine", "p": 1.0}]}}, "Affine"),
], ids=["class_path", "serialised", "inside_OneOf"])
def test_a_geometric_albumentations_transform_is_refused_at_configuration_time(spec, name, tmp_path):
    with pytest.raises(ValueError, match=rf"data\.augment\.albumentations\[0\]: {name} is a geometric "
                                         r"\(DualTransform\) transform: it would move the pixels without moving the "
                                         r"2D / 3D labels and the lens"):
        AugmentConfig(albumentations=[spec])
    yaml_spec = json.dumps(spec)
    with pytest.raises(ValueError, match=rf"{name} is a geometric \(DualTransform\) transform"):
        _datamodule_from_yaml(ALBU_YAML.split("    albumentations:")[0] % f"{tmp_path}/x.tar"
                              + f"    albumentations: [{yaml_spec}]\n")


def test_albumentations_entries_that_are_no_transform_are_named():
    with pytest.raises(ValueError, match=r"albumentations\[1\]: cannot build .*NoSuchTransform"):
        AugmentConfig(albumentations=[{"class_path": "albumentations.CLAHE"},
                                      {"class_path": "albumentations.NoSuchTransform"}])
    with pytest.raises(ValueError, match=r"albumentations\[0\]: cannot build .*os.path is not an albumentations"):
        AugmentConfig(albumentations=[{"class_path": "os.path"}])


@pytest.mark.parametrize("name", ["ToFloat", "Normalize"])
def test_albumentations_transforms_that_change_dtype_are_refused_at_configuration_time(name):
    """Each transform is probed on an RGB uint8 image when the config is read; one that returns another dtype or
    shape (it would kill training at the first sample it fires on) is refused naming the entry."""
    with pytest.raises(ValueError, match=rf"albumentations\[1\]: {name} turns an RGB uint8 image of "
                                         r"\(64, 64, 3\) into float32"):
        AugmentConfig(albumentations=[{"class_path": "albumentations.CLAHE"}, {"class_path": f"albumentations.{name}"}])
    AugmentConfig(albumentations=[{"class_path": "albumentations.CLAHE"}, {"class_path": "albumentations.GaussNoise"}])


def test_egopose_fit_refuses_a_geometric_albumentations_transform_in_one_line(tmp_path):
    from pathlib import Path

    conf = Path(__file__).resolve().parents[2] / "conf"
    proc = egopose("fit", "--config", str(conf / "lifting_cpu.yaml"), "--config",
                   str(conf / "data" / "synthetic_pose.yaml"), "--shards_root", str(tmp_path),
                   "--data.augment.albumentations", "[{class_path: albumentations.HorizontalFlip}]", cwd=tmp_path,
                   timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stderr.rstrip().splitlines()[-1].startswith(
        "egopose: error: data.augment.albumentations[0]: HorizontalFlip is a geometric (DualTransform) transform")
