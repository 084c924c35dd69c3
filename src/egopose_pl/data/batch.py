"""The batch every stage consumes: a dict of fixed-shape tensors (assembled by data/datamodule.py's
BatchBuilder; any dict with these fields works, e.g. default_collate of per-sample rows).

B = batch size, K = 15 heatmap joints, J = 16 pose joints, H x W model input, h x w heatmap grid.
A missing label is a zero tensor plus an explicit mask, never inferred from zeros.
The image leaves the data workers as uint8 and is normalised on the device (see `image` below).

Multi-view (stereo) batches (a run of multi-view sources: every sample of a batch has the same views, V of them,
in the samples' json `views` order) give each per-view field a view axis after the batch axis (S = H = W):
  image          (B, V, 3, S, S) uint8, each view channels-last (image.flatten(0, 1) is a channels-last
                 (B*V, 3, S, S) view); normalise_images takes it as it is. Absent in pose-only mode
  heatmaps       (B, V, K, h, h) float32 targets; input_heatmaps (B, V, K, h, h) pose-only lifter input (each
                 view's corruption from its own 2D, camera and camera-frame 3D)
  joint_weight   (B, V, K); kp2d (B, V, K, 3) each view's model-input px; camera_model (B, V);
                 camera (B, V, CAMERA_PARAMS) each view's model-input camera after augmentation
  extrinsics     (B, V, 4, 4) float32 camera -> device (p_device = R p_camera + t, metres) after augmentation
  pose3d         (B, J, 3) device (head) frame, Neck-relative; root3d (B, 3) the device-frame Neck
  views          list[str] the V view names (one list for the batch)
pose3d_mask, has_3d, action, source and key are as mono. A view's camera-frame pose is
inverse(extrinsics[:, v]) applied to root3d + pose3d, and its camera projects that onto kp2d[:, v].

A loader of `augment_on: device` (data/device_augment.py) delivers the image unwarped, with `warp` (B, [V,] 2, 3)
and `photometric` (B, [V,] DEVICE_PARAMS) float32, `heatmap_sigma` (B,) float32 and `noise_seed` (int) in place of
`heatmaps` and `joint_weight` (with `decode_on: device` also `jpeg`, the undecoded JPEGs whose image slots are still
empty); the stages' on_after_batch_transfer turns it into the batch described here.
"""

from __future__ import annotations

from typing import TypedDict

import torch

from ..constants import device_constant

# a multi-view batch's fields with a view axis after the batch axis (the docstring above)
PER_VIEW_FIELDS = ("image", "heatmaps", "input_heatmaps", "joint_weight", "kp2d", "camera_model", "camera",
                   "extrinsics", "warp", "photometric")

# Camera parameters in one fixed-width vector so fisheye and pinhole samples collate together.
CAMERA_MODEL_IDS = {"kannala_brandt": 0, "equidistant": 1, "pinhole": 2, "ocam": 3}
# kannala_brandt / equidistant: fx fy cx cy k1 k2 k3 k4; pinhole: fx fy cx cy k0 k1 k2 p0 p1 (last slot);
# ocam: fx fy cx cy c d e (its polynomials are not in the vector).
CAMERA_PARAMS = 9


class Batch(TypedDict, total=False):
    """One batch as a dict of tensors: each field's shape, dtype and units beside it (multi-view: the module
    docstring)."""

    image: torch.Tensor          # (B, 3, H, W) uint8 RGB from the loaders (4x less to move), channels-last
                                 # memory (a view of (B, H, W, 3)); the
                                 # stages' on_after_batch_transfer turn it, on the device, into float32
                                 # normalised with IMAGENET mean/std (normalise_images) before any step or
                                 # callback sees it; a float image is taken as already normalised (infer,
                                 # export). Absent in pose-only mode
    heatmaps: torch.Tensor       # (B, K, h, w) float32 ground-truth Gaussian targets
    input_heatmaps: torch.Tensor # (B, K, h, w) pose-only mode: detector-like corrupted heatmaps (lifter input)
    joint_weight: torch.Tensor   # (B, K) float32: 1 where the joint is labelled (visibility > 0), in view or
                                 # not (a labelled joint out of view trains an empty heatmap)
    kp2d: torch.Tensor           # (B, K, 3) float32: x, y in model-input pixels, visibility 0/1/2
    pose3d: torch.Tensor         # (B, J, 3) float32 metres, camera frame, Neck-relative; zeros when absent
    pose3d_mask: torch.Tensor    # (B, J) float32: 1 where that joint's 3D is known and used
    root3d: torch.Tensor         # (B, 3) float32 metres: absolute camera-frame Neck (zeros when absent)
    has_3d: torch.Tensor         # (B,) bool: sample has 3D and its source uses it (lambda_p on/off)
    camera_model: torch.Tensor   # (B,) int64, CAMERA_MODEL_IDS
    camera: torch.Tensor         # (B, CAMERA_PARAMS) float32, model-input pixels (after augmentation)
    action: torch.Tensor         # (B,) int64 action category id, -1 when none
    source: torch.Tensor         # (B,) int64 index of the sample's source in the datamodule's list
    key: list[str]               # sample keys
    extrinsics: torch.Tensor     # multi-view only: (B, V, 4, 4) float32 camera -> device, metres (docstring above)
    views: list[str]             # multi-view only: the V view names, the order of every view axis

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalise_images(image: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) uint8 RGB -> float32 (v / 255 - mean_c) / std_c with IMAGENET_MEAN / IMAGENET_STD,
    on image's device. A floating-point image is returned unchanged (already normalised)."""
    if image.is_floating_point():
        return image
    if image.dtype != torch.uint8 or image.ndim < 3 or image.shape[-3] != 3:
        raise ValueError(f"expected a (..., 3, H, W) uint8 image, got {image.dtype} {tuple(image.shape)}")
    mean = device_constant(IMAGENET_MEAN, torch.float32, image.device)[:, None, None]
    std = device_constant(IMAGENET_STD, torch.float32, image.device)[:, None, None]
    return (image.to(torch.float32) / 255.0 - mean) / std
