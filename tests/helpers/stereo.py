"""Stereo test material: batches of the two-view contract, tiny stereo stages, stereo sample shards."""

from __future__ import annotations

import math

import lightning.pytorch as pl
import numpy as np
import torch

from egopose_pl.camera import synthetic_equidistant_camera, transform_points
from egopose_pl.data.heatmaps import encode, heatmap_size_for
from egopose_pl.data.recipe_runner import ShardWriter
from egopose_pl.data.sample import Sample, View, make_meta, views_meta
from egopose_pl.models import HeatmapNetConfig, LifterConfig
from egopose_pl.skeleton import HEATMAP_TO_POSE, NUM_JOINTS, ROOT_IDX
from egopose_pl.stages import EndToEnd, HeatmapStage, LiftingStage, OptimConfig

from helpers.stage_batches import loader

S = 64  # image px -> 7 x 7 heatmaps


V = 2


BASELINE_M = 0.12  # the two cameras' spacing along the device x axis


def make_stereo_batch(batch_size: int = 4, image_size: int = S, views: int = V, n_3d: int | None = None,
                      seed: int = 0) -> dict:
    """A batch of the stereo contract: one device-frame pose per sample seen by `views` pinhole cameras spaced
    BASELINE_M apart along x (extrinsics camera -> device: a translation), each view's 2D its projection,
    Gaussian target heatmaps per view, noisy input_heatmaps, random normalised images (B, V, 3, S, S)."""
    g = torch.Generator().manual_seed(seed)
    b, h = batch_size, heatmap_size_for(image_size)
    n_3d = b if n_3d is None else n_3d
    pose = torch.randn(b, NUM_JOINTS, 3, generator=g) * 0.3
    pose[:, 0] = 0.0
    pose[:, :, 2] += 1.0  # device frame, the Neck 1 m ahead
    extrinsics = torch.eye(4).repeat(b, views, 1, 1)
    extrinsics[..., 0, 3] = BASELINE_M * (torch.arange(views) - (views - 1) / 2)
    in_camera = pose[:, None] - extrinsics[:, :, None, :3, 3]  # (B, V, J, 3), rotation identity
    joints = in_camera[:, :, HEATMAP_TO_POSE]
    xy = (joints[..., :2] / joints[..., 2:]).clamp(-0.9, 0.9)
    kp2d = torch.cat([(xy + 1) / 2 * (image_size - 1), torch.full((b, views, 15, 1), 2.0)], -1)
    heatmaps, weight = encode(kp2d, image_size, h)
    has_3d = torch.arange(b) < n_3d
    pose = pose - pose[:, :1]
    return {
        "image": torch.randn(b, views, 3, image_size, image_size, generator=g),
        "heatmaps": heatmaps,
        "input_heatmaps": (heatmaps + 0.05 * torch.randn(heatmaps.shape, generator=g)).clamp_min(0),
        "joint_weight": weight,
        "kp2d": kp2d,
        "camera_model": torch.full((b, views), 2, dtype=torch.long),
        "camera": torch.zeros(b, views, 9),
        "extrinsics": extrinsics,
        "pose3d": pose * has_3d[:, None, None],
        "pose3d_mask": has_3d[:, None].float().expand(b, NUM_JOINTS).clone(),
        "root3d": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 1),
        "has_3d": has_3d,
        "action": torch.arange(b) % 9,
        "source": torch.zeros(b, dtype=torch.long),
        "key": [f"st{seed}_{i}" for i in range(b)],
        "views": ["left", "right"][:views] if views <= 2 else [f"view{v}" for v in range(views)],
    }


def small(cls, lifter="dual", views=V, **kw):
    """A tiny stage of `views` views: ResNet-18 with 32 head channels, lifter hidden width 64, 64 px input."""
    kw.setdefault("optim", OptimConfig())
    if cls is HeatmapStage:
        return HeatmapStage(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), views=views, **kw)
    config = LifterConfig(lifter, hidden=64, views=views)
    if cls is LiftingStage:
        return LiftingStage(image_size=S, lifter=config, **kw)
    return EndToEnd(image_size=S, heatmap_net=HeatmapNetConfig(18, 32), lifter=config, **kw)


def fit_and_save(model, tmp_path, name, batches, steps=1, full=False):
    """Trainer.fit on `batches` for `steps` steps, then save_checkpoint (weights only unless `full`)."""
    t = pl.Trainer(accelerator="cpu", max_steps=steps, logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                   default_root_dir=tmp_path)
    t.fit(model, loader(batches))
    path = tmp_path / f"{name}.ckpt"
    t.save_checkpoint(path, weights_only=not full)
    return t, path

STORED, SIZE = 96, 64  # px: stored views, model input


CAMERA = synthetic_equidistant_camera(STORED, 190.0)


VIEWS = ("left", "right")


def rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """(3, 3) Ry(yaw) @ Rx(pitch) @ Rz(roll), radians."""
    cy, sy, cx, sx, cz, sz = (f(a) for a in (yaw, pitch, roll) for f in (math.cos, math.sin))
    return (np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
            @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]))


def rig(symmetric: bool = False) -> dict[str, np.ndarray]:
    """{view: (4, 4) camera -> device} of two glasses cameras 12 cm apart on the device x axis (x right, y down,
    z forward), looking down and a little forward. Symmetric: mirror images about x = 0 (toed out by +-8 deg);
    otherwise the right one sits 1 cm lower and 2 cm forward, yawed 5 deg and rolled 3 deg."""
    pitch = math.radians(-70.0)  # the optical axis 70 deg below the forward direction
    left, right = np.eye(4), np.eye(4)
    left[:3, :3], left[:3, 3] = rotation(math.radians(8.0), pitch), (-0.06, 0.0, 0.0)
    if symmetric:
        right[:3, :3], right[:3, 3] = rotation(math.radians(-8.0), pitch), (0.06, 0.0, 0.0)
    else:
        right[:3, :3], right[:3, 3] = rotation(math.radians(5.0), pitch, math.radians(3.0)), (0.06, 0.01, 0.02)
    return {"left": left, "right": right}


def body(rng: np.random.Generator) -> np.ndarray:
    """(16, 3) float32 device-frame joints of a wearer below and in front of the glasses, the Neck first."""
    pose = np.stack([rng.uniform(-0.35, 0.35, 16), rng.uniform(0.15, 1.5, 16), rng.uniform(0.05, 0.5, 16)], -1)
    pose[ROOT_IDX] = (0.0, 0.18, 0.1)
    return pose.astype(np.float32)


def view_kp2d(camera, extrinsics: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(15, 3) kp2d of the device-frame pose in one view: its projection, visibility 2 in the image, 1 outside."""
    uv = camera.project(transform_points(np.linalg.inv(extrinsics), pose.astype(np.float64))[HEATMAP_TO_POSE])
    return np.concatenate([uv, np.where(camera.in_image(uv), 2.0, 1.0)[:, None]], 1).astype(np.float32)


def stereo_sample(key: str = "st0", seed: int = 0, symmetric: bool = False, images: bool = True,
                  names: tuple[str, str] = VIEWS) -> S.Sample:
    """A consistent stereo sample: each view's kp2d the projection of the device-frame pose, a random image
    inside the image circle (black outside)."""
    rng = np.random.default_rng(seed)
    pose = body(rng)
    yy, xx = np.mgrid[:STORED, :STORED]
    circle = np.hypot(xx - CAMERA.cx, yy - CAMERA.cy) <= STORED / 2 - 1
    views, extrinsics = {}, dict(zip(names, rig(symmetric).values()))
    for name, ext in extrinsics.items():
        image = None
        if images:
            image = rng.integers(20, 255, (STORED, STORED, 3), dtype=np.uint8)
            image[~circle] = 0
        views[name] = View(kp2d=view_kp2d(CAMERA, ext, pose), image=image, image_format="png")
    meta = make_meta("stereo_unit", "train", None, frame=seed, action="walking", action_category=2,
                       views=views_meta({name: (CAMERA, ext) for name, ext in extrinsics.items()}))
    return Sample(key=key, kp2d=None, meta=meta, pose3d=pose, views=views)


def write_stereo(directory, n: int = 6, images: bool = True, prefix: str = "st", **kw) -> str:
    with ShardWriter(directory, "train", max_count=3) as w:
        for i in range(n):
            w.write(stereo_sample(f"{prefix}{i}", i, images=images, **kw))
    return str(directory)

