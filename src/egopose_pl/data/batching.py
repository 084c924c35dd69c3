"""Samples -> Batch dicts (data/batch.py), assembled in place inside the datasets.

A SampleTransform says what happens to every sample (model input size and heatmap codec, pose-only or
images, augmentation, corruption); its BatchBuilder writes each sample into one row of preallocated
buffers: the image warped straight into the batch buffer, the heatmap targets rendered once per batch.
The datasets therefore yield whole batches and the DataLoaders run with batch_size=None.

Pose-only mode decodes no images; `input_heatmaps` are detector-like maps from the 2D labels
(corruption.py), drawn from the training random stream in training and seeded by the sample key
otherwise (the same maps on every pass), or, for a source with `lifter_input: stored`, the sample's
stored `heatmaps.npy` (a real stage-1 network's maps) moved by the same geometry as the labels
(augment.Geometry.warp_heatmaps).
"""

from __future__ import annotations

import math
import zlib
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

from ..camera import Camera, KannalaBrandt, OCam, Pinhole
from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS, ROOT_IDX
from .augment import PROFILES, AugmentConfig, Geometry, Photometric
from .batch import CAMERA_MODEL_IDS, CAMERA_PARAMS
from .corruption import CorruptionConfig, corrupt_heatmaps
from .heatmaps import HeatmapCodec
from .sample import Sample, SampleError

if TYPE_CHECKING:
    from .streams import SourceConfig


def camera_vector(camera: Camera, out: np.ndarray) -> int:
    """Camera -> model id (data/batch.py CAMERA_MODEL_IDS); its parameters are written into
    `out` (CAMERA_PARAMS,) float32."""
    out[:] = 0.0
    out[:4] = camera.fx, camera.fy, camera.cx, camera.cy
    if isinstance(camera, KannalaBrandt):
        out[4:8] = camera.k
    elif isinstance(camera, Pinhole):
        out[4:7], out[7:9] = camera.k, camera.p
    elif isinstance(camera, OCam):
        out[4:7] = camera.affine
    return CAMERA_MODEL_IDS[camera.model]


def shared_empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """Uninitialised tensor; inside a DataLoader worker in shared memory (as default_collate makes its
    batches), so sending it to the main process copies nothing."""
    if get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    elem = torch.empty(0, dtype=dtype)
    # Private torch call, as default_collate makes: the public share_memory_() copies the buffer into shared memory
    # (+0.6 ms a sample at 368 px); tests/test_dependency_apis.py fails when torch changes it.
    return elem.new(elem._typed_storage()._new_shared(math.prod(shape))).view(shape)


class SampleTransform:
    """What happens to every sample: the heatmap codec (model input side, heatmap side, sigma), pose-only
    or images, augmentation (`train`: the profile of each sample's source) and corruption settings.
    Picklable (it travels to the DataLoader workers); `batch(capacity)` starts a BatchBuilder that
    applies it."""

    def __init__(self, codec: HeatmapCodec, pose_only: bool = False, augment: AugmentConfig | None = None,
                 corruption: CorruptionConfig | None = None, train: bool = False):
        self.codec, self.pose_only, self.train = codec, pose_only, train
        self.augment = augment or AugmentConfig()
        self.corruption = corruption or CorruptionConfig()

    def batch(self, capacity: int) -> BatchBuilder:
        return BatchBuilder(self, capacity)


class BatchBuilder:
    """Up to `capacity` samples -> one Batch (data/batch.py), written in place.

    `add` puts one sample in the next row: geometry (resize to the model input, augmentation), the image
    warped straight into its slot of the (capacity, S, S, 3) uint8 buffer and changed there by the
    photometric augmentation, the labels into preallocated arrays. `build` renders the heatmap targets of
    all rows at once and returns the Batch; its `image` is the (n, 3, S, S) channels-last view of the
    buffer (torch.channels_last: what GPU convolutions prefer; pinning and .to(device) keep it). Inside a
    DataLoader worker the image and heatmap buffers are in shared memory.
    """

    def __init__(self, transform: SampleTransform, capacity: int):
        n, k = capacity, NUM_HEATMAP_JOINTS
        s, h = transform.codec.image_size, transform.codec.heatmap_size
        self.transform, self.capacity, self.count, self.keys = transform, capacity, 0, []
        # the large buffers are tensors (shared memory in a worker), the small ones numpy until `build`
        self.tensors: dict[str, torch.Tensor] = {"heatmaps": shared_empty((n, k, h, h), torch.float32)}
        if transform.pose_only:
            self.tensors["input_heatmaps"] = shared_empty((n, k, h, h), torch.float32)
        else:
            self.tensors["image"] = shared_empty((n, s, s, 3), torch.uint8)  # (H, W, 3) rows; permuted in build
        self.arrays = {name: tensor.numpy() for name, tensor in self.tensors.items()}
        self.arrays.update(
            kp2d=np.zeros((n, k, 3), np.float32), pose3d=np.zeros((n, NUM_JOINTS, 3), np.float32),
            pose3d_mask=np.zeros((n, NUM_JOINTS), np.float32), root3d=np.zeros((n, 3), np.float32),
            has_3d=np.zeros(n, bool), camera_model=np.zeros(n, np.int64),
            camera=np.zeros((n, CAMERA_PARAMS), np.float32), action=np.zeros(n, np.int64),
            source=np.zeros(n, np.int64))

    def __len__(self) -> int:
        return self.count

    def add(self, sample: Sample, source: SourceConfig, source_id: int, rng: np.random.Generator,
            photometric: Photometric | None = None) -> None:
        """Fill the next row from `sample`; SampleError (shard, key, reason) leaves the row free."""
        transform, arrays, row = self.transform, self.arrays, self.count
        if row >= self.capacity:
            raise IndexError(f"batch is full ({self.capacity} samples)")
        shard = sample.extra.get("shard", "<memory>")
        if sample.views:  # a source whose first sample is mono, holding stereo ones further on
            raise SampleError(shard, sample.key, f"a multi-view sample (views {', '.join(sample.views)}): these "
                                                 "batches hold mono samples")
        if not transform.pose_only and sample.image is None:
            raise SampleError(shard, sample.key, "no image (a pose-only sample; set pose_only=True)")
        profile = PROFILES[source.augmentation if transform.train else "none"]
        geo = Geometry(sample.camera, sample.kp2d, sample.pose3d, sample.pose3d_mask)
        size = transform.codec.image_size
        try:
            if (geo.camera.width, geo.camera.height) != (size, size):
                geo.resize(size, size)
            if profile.geometry is not None:
                profile.geometry(geo, transform.augment, rng)
        except ValueError as e:  # e.g. a rotation asked of a lens that is not radially symmetric
            raise SampleError(shard, sample.key, f"augmentation: {e}") from None
        kp2d, pose3d, mask = geo.labels()
        if transform.pose_only and source.lifter_input == "stored":
            stored, h = sample.heatmaps, transform.codec.heatmap_size
            if stored is None:
                raise SampleError(shard, sample.key, "no heatmaps.npy (its source has lifter_input: stored; "
                                                     "`egopose heatmaps` writes them)")
            if stored.shape[-1] != h:
                raise SampleError(shard, sample.key, f"heatmaps.npy is {stored.shape[-1]}x{stored.shape[-1]}, a "
                                                     f"{size} px model input takes {h}x{h}")
            geo.warp_heatmaps(stored, (sample.camera.width, sample.camera.height), out=arrays["input_heatmaps"][row])
        elif transform.pose_only:
            corruption_rng = rng if transform.train else np.random.default_rng(zlib.crc32(sample.key.encode()))
            arrays["input_heatmaps"][row] = corrupt_heatmaps(kp2d, geo.camera, pose3d, transform.codec,
                                                             transform.corruption, corruption_rng)
        else:
            slot = arrays["image"][row]
            geo.warp(sample.image, out=slot)
            if photometric is not None and profile.photometric:
                photometric(slot, rng, keep_black=profile.keep_black)
        arrays["kp2d"][row] = kp2d
        known = np.ones(NUM_JOINTS, bool) if mask is None else mask.astype(bool)
        has_3d = bool(pose3d is not None and source.use_3d and known[ROOT_IDX])
        if has_3d:
            root = pose3d[ROOT_IDX]
            arrays["root3d"][row] = root
            arrays["pose3d"][row] = np.where(known[:, None], pose3d - root, 0.0)
            arrays["pose3d_mask"][row] = known
        else:
            arrays["root3d"][row], arrays["pose3d"][row], arrays["pose3d_mask"][row] = 0.0, 0.0, 0.0
        arrays["has_3d"][row] = has_3d
        arrays["camera_model"][row] = camera_vector(geo.camera, arrays["camera"][row])
        category = sample.meta.get("action_category")
        arrays["action"][row] = -1 if category is None else int(category)
        arrays["source"][row] = source_id
        self.keys.append(sample.key)
        self.count += 1

    def build(self) -> dict[str, Any]:
        """The Batch of the rows added so far (n of them; views of the buffers)."""
        n, arrays = self.count, self.arrays
        _, weight = self.transform.codec.encode(arrays["kp2d"][:n], out=arrays["heatmaps"][:n])
        batch: dict[str, Any] = {k: torch.from_numpy(v[:n]) for k, v in arrays.items() if k not in self.tensors}
        batch.update({k: v[:n] for k, v in self.tensors.items()}, joint_weight=torch.from_numpy(weight),
                     key=list(self.keys))
        if "image" in batch:
            batch["image"] = batch["image"].permute(0, 3, 1, 2)
        return batch
