"""augment_on: device (data/device_augment.py) against the host path: from the same seed, the same labels, cameras,
3D and heatmap targets (to float precision) and images within a stated tolerance, mono and stereo, on the CPU device;
the black area stays black; pose-only batches; a few training steps of each stage; bad settings."""

from __future__ import annotations

import dataclasses
import itertools
import math

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from egopose_pl.camera import synthetic_equidistant_camera
from egopose_pl.data.augment import (
    DEVICE_IDENTITY,
    AugmentConfig,
    FisheyeAugment,
    Photometric,
    PhotometricAugment,
)
from egopose_pl.data.batching import SampleTransform
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.device_augment import DEVICE_FIELDS, decode_jpegs, finish_batch
from egopose_pl.data.heatmaps import HeatmapCodec
from egopose_pl.data.sample import Sample, SampleError, decode, encode, make_meta
from egopose_pl.errors import InputError
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.skeleton import HEATMAP_TO_POSE
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage

from helpers.cli import egopose
from helpers.stereo import VIEWS, stereo_sample

SIZE = 64
# every part but noise (its realisation differs: only its strength is the host's) and JPEG (not on the device)
PHOTOMETRIC = PhotometricAugment(color_prob=1.0, tint_prob=1.0, noise_prob=0.0, blur_prob=0.5, jpeg_prob=0.0)
AUGMENT = AugmentConfig(fisheye=FisheyeAugment(rotate_prob=1.0, max_rotate_deg=40.0, flip_prob=0.5, zoom_prob=1.0),
                        photometric=PHOTOMETRIC)
# images, (mean |device - host| in grey levels, share of pixels more than 8 levels apart): stored at the model
# input's size (the recipes' default) the two differ by interpolation (grid_sample against OpenCV's fixed-point
# warp) and rounding (the host rounds after each part): measured 0.24 and 0; stored at another size the worker
# resizes and the device warps, two interpolations where the host makes one: measured 1.0-1.6 and 3-4 %, most of
# it on the edge of the image circle
SAME_SIZE, RESIZED = (0.5, 0.0), (3.0, 0.1)


def textured_sample(key: str, stored: int, seed: int) -> Sample:
    """A mono fisheye sample of a stored x stored equidistant lens: smooth colour texture inside the image circle,
    black outside, kp2d the projection of a random 3D pose."""
    rng = np.random.default_rng(seed)
    camera = synthetic_equidistant_camera(stored, 190.0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (stored, stored, 3), dtype=np.uint8), (0, 0), stored / 24)
    image = cv2.normalize(image, None, 20, 240, cv2.NORM_MINMAX)
    yy, xx = np.mgrid[:stored, :stored]
    image[np.hypot(xx - camera.cx, yy - camera.cy) > stored / 2 - 1] = 0
    theta, phi = rng.uniform(0, math.radians(75), 16), rng.uniform(0, 2 * math.pi, 16)
    pose = (np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
            * rng.uniform(0.2, 1.5, (16, 1))).astype(np.float32)
    kp = np.concatenate([camera.project(pose[HEATMAP_TO_POSE].astype(np.float64)), np.full((15, 1), 2.0)], -1)
    return Sample(key=key, kp2d=kp.astype(np.float32), meta=make_meta("unit", "train", camera), image=image,
                  pose3d=pose)


def smooth_stereo(key: str, seed: int) -> Sample:
    """helpers.stereo's sample with its views' random pixels smoothed (interpolation is compared on images, not
    on per-pixel noise); black outside the image circle as stored."""
    sample = stereo_sample(key, seed)
    for view in sample.views.values():
        inside = view.image.max(-1) > 0
        view.image = cv2.GaussianBlur(view.image, (0, 0), 4.0) * inside[..., None]
    return sample


def build(samples, augment_on: str, augment: AugmentConfig = AUGMENT, views=(), pose_only: bool = False,
          seed: int = 0, decode_on: str = "worker", size: int = SIZE) -> dict:
    """One training batch of `samples` through the BatchBuilder (fisheye profile, seeded rng and photometric)."""
    transform = SampleTransform(HeatmapCodec(size, sigma=1.2), pose_only, augment, train=True, views=views,
                                augment_on=augment_on, decode_on=decode_on)
    builder, rng = transform.batch(len(samples)), np.random.default_rng(seed)
    photometric = None if pose_only else Photometric(augment.photometric, seed + 1)
    for sample in samples:
        builder.add(sample, SourceConfig("unit", ["unused"]), 0, rng, photometric)
    return builder.build()


def assert_equivalent(host: dict, device: dict, tolerance: tuple[float, float] = SAME_SIZE) -> None:
    """Every field of the host batch in the finished device batch: labels, cameras and 3D exact, heatmaps to
    float precision, images within `tolerance` (mean absolute difference, share of pixels more than 8 apart)."""
    assert set(device) == set(host) and not set(DEVICE_FIELDS) & set(device)
    for name, value in host.items():
        if name == "image":
            assert device["image"].dtype == torch.uint8 and device["image"].shape == value.shape
            assert device["image"].stride() == value.stride()  # channels-last, as the loaders deliver it
            diff = (device["image"].float() - value.float()).abs()
            mean, far = diff.mean(), (diff > 8).float().mean()
            assert mean < tolerance[0] and far <= tolerance[1], (mean, far)
        elif name == "heatmaps":
            torch.testing.assert_close(device[name], value, atol=1e-6, rtol=0)
        elif torch.is_tensor(value):
            assert torch.equal(device[name], value), name
        else:
            assert device[name] == value, name


@pytest.mark.parametrize("stored", [SIZE, 96])  # the model input's size, and resized in the worker
def test_device_path_gives_the_host_paths_mono_batch(stored):
    samples = [textured_sample(f"m{i}", stored, i) for i in range(8)]
    host, shipped = build(samples, "host"), build(samples, "device")
    assert "heatmaps" not in shipped and shipped["warp"].shape == (8, 2, 3)
    assert_equivalent(host, finish_batch(shipped, HeatmapCodec(SIZE)), SAME_SIZE if stored == SIZE else RESIZED)


def test_device_path_gives_the_host_paths_stereo_batch():
    samples = [smooth_stereo(f"st{i}", i) for i in range(6)]
    host, shipped = build(samples, "host", views=VIEWS), build(samples, "device", views=VIEWS)
    assert shipped["warp"].shape == (6, 2, 2, 3) and shipped["photometric"].shape[:2] == (6, 2)
    assert_equivalent(host, finish_batch(shipped, HeatmapCodec(SIZE)), RESIZED)  # views stored at 96 px


def test_pose_only_device_batches_render_the_host_targets():
    samples = [textured_sample(f"p{i}", SIZE, i) for i in range(6)]
    for sample in samples:
        sample.image = None
    host, shipped = build(samples, "host", pose_only=True), build(samples, "device", pose_only=True)
    assert "image" not in shipped and "warp" not in shipped
    assert_equivalent(host, finish_batch(shipped, HeatmapCodec(SIZE)))


def test_the_black_area_stays_black_and_the_noise_has_the_drawn_strength():
    samples = [textured_sample(f"b{i}", SIZE, i) for i in range(6)]
    strong = dataclasses.replace(PHOTOMETRIC, noise_prob=1.0, noise_std=(0.05, 0.05), blur_prob=1.0)
    noisy = build(samples, "device", dataclasses.replace(AUGMENT, photometric=strong))
    out = finish_batch(noisy, HeatmapCodec(SIZE))["image"]
    identity = torch.from_numpy(DEVICE_IDENTITY).expand(6, -1)
    warped = finish_batch({**noisy, "photometric": identity}, HeatmapCodec(SIZE))["image"]  # the warp alone
    black = (warped <= 3).all(1, keepdim=True).expand_as(out)
    assert black.float().mean() > 0.1 and (out[black] == 0).all()
    assert (out[~black].float() - warped[~black].float()).abs().mean() > 2.0
    torch.testing.assert_close(finish_batch(noisy, HeatmapCodec(SIZE))["image"], out, atol=0, rtol=0)  # seeded
    flat = {**noisy, "image": torch.full_like(noisy["image"], 128), "warp": torch.eye(3)[:2].expand(6, 2, 3)}
    flat["photometric"] = noisy["photometric"].clone()
    flat["photometric"][:, :11] = torch.cat([torch.ones(2), torch.eye(3).flatten()])  # no tone, no tint
    flat["photometric"][:, 14:] = 0.0  # no blur, no mask
    deviation = finish_batch(flat, HeatmapCodec(SIZE))["image"].float() - 128
    # half-resolution noise upsampled bilinearly, as the host's noise bank: std between 0.5 and 1.05 x the drawn
    assert 0.5 * 0.05 * 255 < deviation.std() < 1.05 * 0.05 * 255 and abs(deviation.mean()) < 0.5


def stored(sample: Sample, image_format: str = "jpg", decode_images: bool = True) -> Sample:
    """`sample` with its images (each view's) in `image_format`, written as shard members and read back as the
    workers read them: decoded, or (decode_images False) with only their bytes."""
    for holder in [sample, *sample.views.values()]:
        holder.image_format = image_format
    return decode(encode(sample), "unit.tar", decode_images=decode_images)


def test_decoding_on_the_device_gives_the_workers_batch_exactly():
    """decode_on: device against the workers' decode, from the same seed, on the CPU device: every field equal (the
    same libjpeg-turbo pixels). A JPEG at the model input's size goes to the device; a PNG and a JPEG at another
    size in the same batch are decoded (and resized) in the worker."""
    plan = [(SIZE, "jpg")] * 4 + [(SIZE, "png"), (96, "jpg")]
    originals = [textured_sample(f"d{i}", side, i) for i, (side, _) in enumerate(plan)]
    decoded = [stored(s, fmt) for s, (_, fmt) in zip(originals, plan)]
    undecoded = [stored(s, fmt, decode_images=False) for s, (_, fmt) in zip(originals, plan)]
    assert all(s.image is None and s.image_bytes for s in undecoded)
    shipped = build(undecoded, "device", decode_on="device")
    assert [entry is not None for entry in shipped["jpeg"]] == [True] * 4 + [False, False]
    assert shipped["jpeg"][0] == ("unit.tar", encode(originals[0])["jpg"])
    worker = finish_batch(build(decoded, "device"), HeatmapCodec(SIZE))
    device = finish_batch(shipped, HeatmapCodec(SIZE))
    assert set(device) == set(worker)
    for name, value in worker.items():
        assert torch.equal(device[name], value) if torch.is_tensor(value) else device[name] == value, name


def test_decoding_on_the_device_gives_the_workers_stereo_batch_exactly():
    originals = [smooth_stereo(f"sd{i}", i) for i in range(3)]  # views stored at 96 px: the model input here
    worker = build([stored(s) for s in originals], "device", views=VIEWS, size=96)
    shipped = build([stored(s, decode_images=False) for s in originals], "device", views=VIEWS, size=96,
                    decode_on="device")
    assert len(shipped["jpeg"]) == 6 and all(entry is not None for entry in shipped["jpeg"])
    worker, device = finish_batch(worker, HeatmapCodec(96)), finish_batch(shipped, HeatmapCodec(96))
    assert device["image"].shape == (3, 2, 3, 96, 96) and torch.equal(device["image"], worker["image"])
    assert torch.equal(device["heatmaps"], worker["heatmaps"]) and torch.equal(device["kp2d"], worker["kp2d"])


def test_a_jpeg_that_does_not_decode_on_the_device_names_its_shard_and_key():
    samples = [stored(textured_sample(f"c{i}", SIZE, i), decode_images=False) for i in range(3)]
    samples[1].image_bytes = samples[1].image_bytes[: len(samples[1].image_bytes) // 2]  # header intact, data cut
    shipped = build(samples, "device", decode_on="device")
    with pytest.raises(SampleError, match=r"^unit.tar: sample 'c1': jpg does not decode on the device"):
        finish_batch(shipped, HeatmapCodec(SIZE))


def test_a_jpeg_of_another_size_than_its_slot_names_its_shard_and_key():
    image = torch.zeros((2, 3, SIZE, SIZE), dtype=torch.uint8)
    small = encode(textured_sample("s0", 32, 0))["jpg"]
    with pytest.raises(SampleError, match=r"^unit.tar: sample 'k1': jpg decodes to \(3, 32, 32\) on the device, "
                                          r"not \(3, 64, 64\)$"):
        decode_jpegs(image, [None, ("unit.tar", small)], ["k0", "k1"])


def test_a_sample_failing_in_a_row_leaves_no_bytes_for_the_device():
    """A stereo sample whose left JPEG went to the device list and whose right PNG then fails to decode in the
    worker is skipped (SampleError); the next sample in that row, decoded in the worker, leaves no stale bytes."""
    transform = SampleTransform(HeatmapCodec(96, sigma=1.2), augment=AUGMENT, train=True, views=VIEWS,
                                augment_on="device", decode_on="device")
    builder, rng, source = transform.batch(2), np.random.default_rng(0), SourceConfig("unit", ["unused"])
    bad = smooth_stereo("bad", 0)
    bad.views["left"].image_format, bad.views["right"].image_format = "jpg", "png"
    bad = decode(encode(bad), "unit.tar", decode_images=False)
    bad.views["right"].image_bytes = bad.views["right"].image_bytes[:40]  # its header (size) intact, no data
    with pytest.raises(SampleError, match=r"^unit.tar: sample 'bad': png does not decode$"):
        builder.add(bad, source, 0, rng)
    assert builder.jpeg == {0: bad.views["left"].image_bytes}  # taken before the right view failed
    builder.add(stored(smooth_stereo("good", 1), "png", decode_images=False), source, 0, rng)
    assert len(builder) == 1 and builder.build()["jpeg"] == [None, None]


def tiny(cls):
    """A tiny stage at SIZE px: ResNet-18 with 32 head channels, lifter hidden width 64."""
    if cls is HeatmapStage:
        return HeatmapStage(image_size=SIZE, heatmap_net=HeatmapNetConfig(18, 32))
    if cls is LiftingStage:
        return LiftingStage(image_size=SIZE, lifter=LifterConfig("dual", hidden=64))
    return EndToEnd(image_size=SIZE, heatmap_net=HeatmapNetConfig(18, 32), lifter=LifterConfig("dual", hidden=64))


@pytest.mark.parametrize("cls,workers,decode_on", [(HeatmapStage, 1, "worker"), (HeatmapStage, 1, "device"),
                                                   (LiftingStage, 0, "worker"), (EndToEnd, 0, "device")])
def test_each_stage_trains_a_few_steps_on_the_device_path(cls, workers, decode_on, make_fisheye_shards, tmp_path):
    paths, _ = make_fisheye_shards(n_shards=2, per_shard=4, size=SIZE, image=cls is not LiftingStage)
    source = SourceConfig("ego", paths)
    dm = EgoPoseDataModule(train_sources=[source], val_sources=[source], batch_size=4, num_workers=workers,
                           image_size=SIZE, batches_per_epoch=2, shuffle_buffer=4, pose_only=cls is LiftingStage,
                           augment_on="device", decode_on=decode_on)
    seen = []

    class Batches(pl.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            seen.append(sorted(batch))

    if decode_on == "device":  # the loader's batches carry every JPEG undecoded (stored at the model input's size)
        loader = dm.train_dataloader()
        assert [entry is not None for batch in itertools.islice(loader, 2) for entry in batch["jpeg"]] == [True] * 8
        loader.close()

    trainer = pl.Trainer(accelerator="cpu", max_steps=2, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         default_root_dir=tmp_path, callbacks=[Batches()])
    trainer.fit(tiny(cls), dm)
    assert trainer.global_step == 2 and torch.isfinite(trainer.callback_metrics["val/loss"])
    assert all("heatmaps" in keys and "joint_weight" in keys and "warp" not in keys for keys in seen)


def test_bad_augment_on_settings_are_one_line_errors():
    with pytest.raises(InputError, match=r"^data.augment_on must be 'host' or 'device', got 'gpu'$"):
        EgoPoseDataModule(augment_on="gpu")
    with pytest.raises(InputError, match="data.augment.albumentations runs on the host only"):
        EgoPoseDataModule(augment_on="device", augment=AugmentConfig(
            albumentations=[{"class_path": "albumentations.CLAHE"}]))
    with pytest.raises(InputError, match=r"^data.decode_on: device needs data.augment_on: device"):
        EgoPoseDataModule(decode_on="device")
    with pytest.raises(InputError, match=r"^data.decode_on must be 'worker' or 'device', got 'gpu'$"):
        EgoPoseDataModule(augment_on="device", decode_on="gpu")


def test_egopose_fit_refuses_an_unknown_augment_on_in_one_line(tmp_path):
    from pathlib import Path

    conf = Path(__file__).resolve().parents[2] / "conf"
    proc = egopose("fit", "--config", str(conf / "lifting_cpu.yaml"), "--config",
                   str(conf / "data" / "synthetic_pose.yaml"), "--shards_root", str(tmp_path),
                   "--data.augment_on", "gpu", cwd=tmp_path, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "egopose fit: error: Parser key \"data.augment_on\": Expected a typing.Literal['host', 'device']. Got " \
           "value: gpu" in proc.stderr.splitlines()
