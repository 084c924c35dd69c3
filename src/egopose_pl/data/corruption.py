"""Detector-like heatmaps rendered from 2D labels (pose-only mode: the lifter's input without images).

A real heatmap detector is less sure where the body is small in the image. The spread of each joint's
Gaussian therefore grows where the image has few pixels per centimetre at that joint:

    density_j = mean pixel displacement of a 1 cm step perpendicular to the joint's viewing ray
                (camera.project of the 3D joint and of two 1 cm offsets, in model-input pixels)
    scale_j   = clip(ref_px_per_cm * image_size / 368 / density_j, 1, max_sigma_scale)
    sigma_j   = sigma * scale_j

This is the reference's local density (radial (dr/dtheta)/d and tangential (r/sin theta)/d averaged),
computed numerically through the one camera model, so it holds for any lens. With the xR-EgoPose lens
on a 368 crop the neck sits at ~6 px/cm (scale 1) and the feet at ~1.3 px/cm (scale ~3 at the default
cap). Samples without 3D use scale 1. On top: Gaussian jitter of the centre (jitter_std heatmap px times
scale_j), occasional missed joints (all-zero map) and left/right confusions (the maps of one left/right
pair swapped). Each part has a probability; 0 turns it off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Camera, pixel_density
from ..skeleton import HEATMAP_FLIP_PERM, HEATMAP_TO_POSE
from .heatmaps import HeatmapCodec

REF_IMAGE_SIZE = 368


@dataclass(frozen=True)
class CorruptionConfig:
    density_prob: float = 1.0  # chance per sample that sigma grows with low pixel density
    ref_px_per_cm: float = 6.0  # density (at a 368 input) that keeps the base sigma (~ the neck)
    max_sigma_scale: float = 3.0
    jitter_prob: float = 1.0  # chance per sample of jittering every joint's centre
    jitter_std: float = 0.5  # heatmap pixels, times the joint's sigma scale
    miss_prob: float = 0.03  # chance per joint of an all-zero map
    swap_prob: float = 0.05  # chance per sample of swapping one left/right pair


def sigma_scale(camera: Camera, pose3d: np.ndarray | None, image_size: int, cfg: CorruptionConfig) -> np.ndarray:
    """(K,) factor >= 1 on the heatmap sigma of each heatmap joint from its pixel density."""
    if pose3d is None:
        return np.ones(len(HEATMAP_TO_POSE))
    radial, tangential = pixel_density(camera, pose3d[HEATMAP_TO_POSE])
    density = np.sqrt(radial * tangential)  # px per cm, geometric mean of the two directions
    ref = cfg.ref_px_per_cm * image_size / REF_IMAGE_SIZE
    scale = np.where(np.isfinite(density) & (density > 0), ref / np.where(density > 0, density, 1.0), 1.0)
    return np.clip(scale, 1.0, cfg.max_sigma_scale)


def corrupt_heatmaps(kp2d: np.ndarray, camera: Camera, pose3d: np.ndarray | None, codec: HeatmapCodec,
                     cfg: CorruptionConfig, rng: np.random.Generator) -> np.ndarray:
    """kp2d (K, 3) model-input px, camera and absolute camera-frame pose3d (J, 3) metres (or None) of
    the same (augmented) sample -> (K, h, h) float32 detector-like heatmaps (codec: sizes, base sigma)."""
    kp = np.asarray(kp2d, np.float32).copy()
    scale = sigma_scale(camera, pose3d, codec.image_size, cfg) if rng.random() < cfg.density_prob \
        else np.ones(len(kp))
    if cfg.jitter_prob > 0 and rng.random() < cfg.jitter_prob:
        kp[:, :2] += rng.normal(0.0, 1.0, (len(kp), 2)) * (cfg.jitter_std * codec.stride * scale)[:, None]
    if cfg.swap_prob > 0 and rng.random() < cfg.swap_prob:
        sided = np.flatnonzero(HEATMAP_FLIP_PERM != np.arange(len(kp)))
        i = int(rng.choice(sided))
        j = int(HEATMAP_FLIP_PERM[i])
        kp[[i, j]] = kp[[j, i]]
        scale[[i, j]] = scale[[j, i]]
    maps, _ = codec.encode(kp, (codec.sigma * scale).astype(np.float32))
    if cfg.miss_prob > 0:
        maps[rng.random(len(kp)) < cfg.miss_prob] = 0.0
    return maps.astype(np.float32)
