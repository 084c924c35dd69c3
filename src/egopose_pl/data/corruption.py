"""Detector-like heatmaps rendered from 2D labels (pose-only mode: the lifter's input without images).

Each heatmap joint's map is an unnormalised Gaussian at its label (peak 1 for a confident joint),
changed the way a heatmap detector's output differs from the ground truth: from what the detector sees
(visibility, confusable joints), never from where the joint is in 3D:

- width: sigma_j = sigma * w_j, w_j = width_median * exp(N(0, width_std)) per joint (lognormal);
- visible joints (kp2d visibility 2): peak U(peak_range); with split_prob a second mode;
- occluded joints (visibility 1): peak U(occluded_peak_range), w_j times U(occluded_width_range); with
  occluded_split_prob a second mode;
- a second mode has the joint's width and U(split_peak_range) times its height (above 1 it outshines
  the right one) and sits at the labelled left/right partner or at a fraction U(split_limb_range) of
  the way along the limb to the labelled parent (one of the two that exist, at random);
- jitter of every centre (jitter_prob per sample): N(0, jitter_std * w_j) heatmap px per axis;
- the maps of one left/right pair swapped (swap_prob per sample), missed joints (miss_prob per joint);
- unlabelled joints and centres outside the heatmap grid give all-zero maps (the heatmap codec; the
  second mode of such a joint too).

A joint with a second mode gets the maximum of its two Gaussians; the peak factor then multiplies the
whole map. Labels without occlusion flags (visibility 2 or 0 only) get the visible-joint parts only.

The defaults match a short-trained ResNet-18 stage 1 (400 steps of batch 8; 256 px input, 31x31 maps,
sigma 2, test PCK@0.1 0.68) on synthetic fisheye frames: per visible / occluded joint the quartiles of
peak height and width (from the area above half the peak) and the median 2D error of the argmax.

Optionally (density_prob per sample, 0 by default) w_j also grows where the image has few pixels per cm
at the joint, an exact function of its depth that a lifter reads off the map width (kept to measure
that leak):

    density_j = geometric mean of the radial and tangential pixel displacement of a 1 cm step
                perpendicular to the joint's viewing ray (camera.pixel_density, model-input px)
    w_j      *= clip(ref_px_per_cm * image_size / 368 / density_j, 1, max_sigma_scale)

With the xR-EgoPose lens on a 368 crop that factor is 1.11 at 0.3 m, 1.48 at 0.4 m and 1.85 at 0.5 m on
the optical axis (about proportional to the distance, up to the cap). Samples without 3D keep factor 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Camera, pixel_density
from ..skeleton import HEATMAP_BONES, HEATMAP_FLIP_PERM, HEATMAP_TO_POSE, NUM_HEATMAP_JOINTS
from .heatmaps import HeatmapCodec

REF_IMAGE_SIZE = 368
HEATMAP_PARENT = np.full(NUM_HEATMAP_JOINTS, -1, np.int64)  # parent heatmap joint, -1 for the Neck
HEATMAP_PARENT[HEATMAP_BONES[:, 1]] = HEATMAP_BONES[:, 0]


@dataclass(frozen=True)
class CorruptionConfig:
    """Probabilities (0 turns a part off) and ranges; widths and peaks are factors, jitter heatmap px."""

    width_median: float = 1.4  # median width factor
    width_std: float = 0.2  # std of log(width factor), per joint
    peak_range: tuple[float, float] = (0.25, 0.65)  # peak of a visible joint
    split_prob: float = 0.5  # chance per visible joint of a second mode
    occluded_peak_range: tuple[float, float] = (0.15, 0.6)  # peak of an occluded joint
    occluded_width_range: tuple[float, float] = (1.0, 1.1)  # extra width factor of an occluded joint
    occluded_split_prob: float = 0.6  # chance per occluded joint of a second mode
    split_peak_range: tuple[float, float] = (0.5, 1.3)  # second mode's height / first's (> 1: it wins)
    split_limb_range: tuple[float, float] = (0.3, 0.7)  # its place along the limb, fraction towards the parent
    jitter_prob: float = 1.0  # chance per sample of jittering every joint's centre
    jitter_std: float = 0.9  # heatmap px, times the joint's width factor
    miss_prob: float = 0.01  # chance per joint of an all-zero map
    swap_prob: float = 0.05  # chance per sample of swapping one left/right pair
    density_prob: float = 0.0  # chance per sample that the width grows with low pixel density
    ref_px_per_cm: float = 6.0  # density (at a 368 input) that keeps the base sigma (~ the neck)
    max_sigma_scale: float = 3.0


def sigma_scale(camera: Camera, pose3d: np.ndarray | None, image_size: int, cfg: CorruptionConfig) -> np.ndarray:
    """(K,) factor >= 1 on the heatmap sigma of each heatmap joint from its pixel density."""
    if pose3d is None:
        return np.ones(NUM_HEATMAP_JOINTS)
    radial, tangential = pixel_density(camera, pose3d[HEATMAP_TO_POSE])
    density = np.sqrt(radial * tangential)  # px per cm, geometric mean of the two directions
    ref = cfg.ref_px_per_cm * image_size / REF_IMAGE_SIZE
    scale = np.where(np.isfinite(density) & (density > 0), ref / np.where(density > 0, density, 1.0), 1.0)
    return np.clip(scale, 1.0, cfg.max_sigma_scale)


def second_modes(kp: np.ndarray, joints: np.ndarray, cfg: CorruptionConfig, rng: np.random.Generator) -> np.ndarray:
    """kp (K, 3) image px, joints (n,) -> (n, 3) centres of their second modes: the labelled left/right
    partner, or a point along the limb to the labelled parent; visibility 0 (no mode) where neither is."""
    out = np.zeros((len(joints), 3), np.float32)
    for n, j in enumerate(joints):
        partner, parent = HEATMAP_FLIP_PERM[j], HEATMAP_PARENT[j]
        targets = []
        if partner != j and kp[partner, 2] > 0:
            targets.append(kp[partner, :2])
        if parent >= 0 and kp[parent, 2] > 0:
            targets.append(kp[j, :2] + rng.uniform(*cfg.split_limb_range) * (kp[parent, :2] - kp[j, :2]))
        if targets:
            out[n, :2], out[n, 2] = targets[int(rng.integers(len(targets)))], 2.0
    return out


def corrupt_heatmaps(kp2d: np.ndarray, camera: Camera, pose3d: np.ndarray | None, codec: HeatmapCodec,
                     cfg: CorruptionConfig, rng: np.random.Generator) -> np.ndarray:
    """kp2d (K, 3) model-input px with visibility 0/1/2, camera and absolute camera-frame pose3d (J, 3)
    metres (or None; used only by the density option) of the same (augmented) sample -> (K, h, h) float32
    detector-like heatmaps (codec: sizes and the base sigma in heatmap px)."""
    kp = np.asarray(kp2d, np.float32).copy()
    k = len(kp)
    occluded = kp[:, 2] == 1
    scale = cfg.width_median * np.exp(rng.normal(0.0, cfg.width_std, k))
    scale[occluded] *= rng.uniform(*cfg.occluded_width_range, int(occluded.sum()))
    if rng.random() < cfg.density_prob:
        scale *= sigma_scale(camera, pose3d, codec.image_size, cfg)
    peak = np.where(occluded, rng.uniform(*cfg.occluded_peak_range, k), rng.uniform(*cfg.peak_range, k))
    if rng.random() < cfg.jitter_prob:
        kp[:, :2] += rng.normal(0.0, 1.0, (k, 2)) * (cfg.jitter_std * codec.stride * scale)[:, None]
    sig = (codec.sigma * scale).astype(np.float32)
    maps, _ = codec.encode(kp, sig)
    drawn = (kp[:, 2] > 0) & codec.in_view(kp)  # labelled with the first centre on the grid
    split = np.flatnonzero(rng.random(k) < np.where(occluded, cfg.occluded_split_prob, cfg.split_prob))
    if len(split):
        extra, _ = codec.encode(second_modes(kp, split, cfg, rng), sig[split])
        extra *= rng.uniform(*cfg.split_peak_range, len(split))[:, None, None]
        maps[split] = np.maximum(maps[split], extra)
    maps *= (peak * drawn)[:, None, None]  # no second mode either where the joint itself is not drawn
    if rng.random() < cfg.swap_prob:
        i = int(rng.choice(np.flatnonzero(HEATMAP_FLIP_PERM != np.arange(k))))
        maps[[i, HEATMAP_FLIP_PERM[i]]] = maps[[HEATMAP_FLIP_PERM[i], i]]
    maps[rng.random(k) < cfg.miss_prob] = 0.0
    return maps.astype(np.float32)
