"""Samples -> Batch dicts (data/batch.py), assembled in place inside the datasets.

A SampleTransform says what happens to every sample (model input size and heatmap codec, pose-only or
images, augmentation, corruption); its BatchBuilder writes each sample into one row of preallocated
buffers: the image warped straight into the batch buffer, the heatmap targets rendered once per batch.
The datasets therefore yield whole batches and the DataLoaders run with batch_size=None.

A multi-view (stereo) transform (`views`: the run's view names) gives every per-view field a view axis after
the batch axis (data/batch.py): each view is filled as a mono sample is (the same per-view code), its
geometry from augment.RigGeometry; a batch holds one kind, so a mono sample in a stereo batch, a stereo one in
a mono batch, or a sample with other views (names or order) is a SampleError.

`augment_on: device` (data/device_augment.py): every draw and every label, camera and 3D update is made here
as on the host path, but each image only goes into its slot as decoded (resized when stored at another size),
with the affine of its geometric draw (`warp`) and its photometric draw (`photometric`); no heatmap targets.
The stages' on_after_batch_transfer does the rest on the device. With `decode_on: device` the workers decode no
JPEG stored at the model input's size either: its bytes go into the batch's `jpeg` list, its slot is left for the
device to decode into (other images are decoded here as before).

Pose-only mode decodes no images; `input_heatmaps` are detector-like maps from the 2D labels
(corruption.py), drawn from the training random stream in training and seeded by the sample key
otherwise (the same maps on every pass), or, for a source with `lifter_input: stored`, the sample's
stored `heatmaps.npy` (a real stage-1 network's maps) moved by the same geometry as the labels
(augment.Geometry.warp_heatmaps).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import cv2
import numpy as np
import torch
from torch.utils.data import get_worker_info

from ..camera import Camera, KannalaBrandt, OCam, Pinhole
from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS, ROOT_IDX
from .augment import (
    DEVICE_IDENTITY,
    DEVICE_PARAMS,
    PROFILES,
    AugmentConfig,
    Geometry,
    Photometric,
    Profile,
    RigGeometry,
    rig_geometry,
)
from .batch import CAMERA_MODEL_IDS, CAMERA_PARAMS
from .corruption import CorruptionConfig, corrupt_heatmaps
from .heatmaps import HeatmapCodec
from .sample import Sample, SampleError, View, decode_image
from .sources import SourceConfig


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
    # (+0.6 ms a sample at 368 px); tests/unit/test_dependency_apis.py fails when torch changes it.
    return elem.new(elem._typed_storage()._new_shared(math.prod(shape))).view(shape)


class SampleTransform:
    """What happens to every sample: the heatmap codec (model input side, heatmap side, sigma), pose-only
    or images, augmentation (`train`: the profile of each sample's source) and corruption settings,
    `views`: the view names of a multi-view (stereo) run, in batch order (() for mono samples),
    `augment_on`: "host" (images augmented and targets rendered here) or "device" (data/device_augment.py), and
    `decode_on`: "worker" or, with augment_on "device", "device" (module docstring). Picklable (it travels to the
    DataLoader workers); `batch(capacity)` starts a BatchBuilder that applies it."""

    def __init__(self, codec: HeatmapCodec, pose_only: bool = False, augment: AugmentConfig | None = None,
                 corruption: CorruptionConfig | None = None, train: bool = False, views: Sequence[str] = (),
                 augment_on: str = "host", decode_on: str = "worker"):
        self.codec, self.pose_only, self.train, self.augment_on = codec, pose_only, train, augment_on
        self.decode_on = decode_on
        self.augment = augment or AugmentConfig()
        self.corruption = corruption or CorruptionConfig()
        self.views = tuple(views)

    @property
    def decodes_images(self) -> bool:
        """Whether samples reach the batch with their images decoded (else with their bytes, or none: pose-only)."""
        return not self.pose_only and self.decode_on == "worker"

    def batch(self, capacity: int) -> BatchBuilder:
        return BatchBuilder(self, capacity)


class BatchBuilder:
    """Up to `capacity` samples -> one Batch (data/batch.py), written in place.

    `add` puts one sample in the next row: geometry (resize to the model input, augmentation), the image
    warped straight into its slot of the (capacity, S, S, 3) uint8 buffer and changed there by the
    photometric augmentation, the labels into preallocated arrays. `build` renders the heatmap targets of
    all rows at once and returns the Batch; its `image` is the (n, 3, S, S) channels-last view of the
    buffer (torch.channels_last: what GPU convolutions prefer; pinning and .to(device) keep it). Inside a
    DataLoader worker the image and heatmap buffers are in shared memory. A multi-view transform's buffers
    have a view axis after the row: (capacity, V, S, S, 3) images, (n, V, 3, S, S) in the Batch. On the device
    path (augment_on "device") `add` copies the decoded image into its slot with its draws beside it and `build`
    renders no targets (data/device_augment.py).
    """

    def __init__(self, transform: SampleTransform, capacity: int):
        n, k = capacity, NUM_HEATMAP_JOINTS
        s, h = transform.codec.image_size, transform.codec.heatmap_size
        v = len(transform.views)
        lead = (n, v) if v else (n,)  # the per-view fields' leading axes
        self.transform, self.capacity, self.count, self.keys, self.shards = transform, capacity, 0, [], []
        self.on_device = transform.augment_on == "device"
        # the large buffers are tensors (shared memory in a worker), the small ones numpy until `build`
        self.tensors: dict[str, torch.Tensor] = {} if self.on_device else {
            "heatmaps": shared_empty((*lead, k, h, h), torch.float32)}
        if transform.pose_only:
            self.tensors["input_heatmaps"] = shared_empty((*lead, k, h, h), torch.float32)
        else:
            self.tensors["image"] = shared_empty((*lead, s, s, 3), torch.uint8)  # (H, W, 3) slots; permuted in build
        self.arrays = {name: tensor.numpy() for name, tensor in self.tensors.items()}
        self.arrays.update(
            kp2d=np.zeros((*lead, k, 3), np.float32), pose3d=np.zeros((n, NUM_JOINTS, 3), np.float32),
            pose3d_mask=np.zeros((n, NUM_JOINTS), np.float32), root3d=np.zeros((n, 3), np.float32),
            has_3d=np.zeros(n, bool), camera_model=np.zeros(lead, np.int64),
            camera=np.zeros((*lead, CAMERA_PARAMS), np.float32), action=np.zeros(n, np.int64),
            source=np.zeros(n, np.int64))
        if v:
            self.arrays["extrinsics"] = np.zeros((n, v, 4, 4), np.float32)
        if self.on_device and not transform.pose_only:
            self.arrays.update(warp=np.zeros((*lead, 2, 3), np.float32),
                               photometric=np.zeros((*lead, DEVICE_PARAMS), np.float32))
        self.images_per_row = max(v, 1)
        # decode_on "device": image slot (row * images_per_row + view) -> the JPEG bytes left to the device to decode
        self.jpeg: dict[int, bytes] | None = {} if transform.decode_on == "device" and not transform.pose_only else None

    def __len__(self) -> int:
        return self.count

    def add(self, sample: Sample, source: SourceConfig, source_id: int, rng: np.random.Generator,
            photometric: Photometric | None = None) -> None:
        """Fill the next row from `sample`; SampleError (shard, key, reason) leaves the row free."""
        transform, arrays, row = self.transform, self.arrays, self.count
        if row >= self.capacity:
            raise IndexError(f"batch is full ({self.capacity} samples)")
        shard = sample.extra.get("shard", "<memory>")

        def fail(reason: str) -> NoReturn:
            raise SampleError(shard, sample.key, reason)

        sample, views = self._checked(sample, source, fail)
        if self.jpeg is not None:  # a sample that failed in this row before left nothing for the device
            for slot in range(row * self.images_per_row, (row + 1) * self.images_per_row):
                self.jpeg.pop(slot, None)
        profile = PROFILES[source.augmentation if transform.train else "none"]
        geo, slots, pose3d, mask = self._geometry(sample, views, profile, rng, fail)
        corruption_rng = None
        if transform.pose_only and source.lifter_input == "rendered":
            corruption_rng = rng if transform.train else np.random.default_rng(zlib.crc32(sample.key.encode()))
        if views:
            for slot, (name, view_geo, extrinsics) in enumerate(slots):
                self._fill_view((row, slot), view_geo, sample.views[name], None, sample.cameras[name], source,
                                rng, corruption_rng, photometric, profile, fail)
                arrays["extrinsics"][row, slot] = extrinsics
        else:
            pose3d, mask = self._fill_view((row,), geo, sample, sample.heatmaps, sample.camera, source, rng,
                                           corruption_rng, photometric, profile, fail)
        self._fill_pose(row, pose3d, mask, source)
        category = sample.meta.get("action_category")
        arrays["action"][row] = -1 if category is None else int(category)
        arrays["source"][row] = source_id
        self.keys.append(sample.key)
        self.shards.append(shard)
        self.count += 1

    def _checked(self, sample: Sample, source: SourceConfig,
                 fail: Callable[[str], NoReturn]) -> tuple[Sample, tuple[str, ...]]:
        """`sample` as the batch takes it (its `source.view` alone, if set) and its view names (() mono); fails
        when its kind (mono / multi-view, view names and order) is not the batch's, an image is missing outside
        pose-only mode, or a multi-view source asks for stored heatmaps."""
        transform = self.transform
        if source.view is not None:
            try:
                sample = sample.one_view(source.view)
            except ValueError as e:
                fail(f"source {source.name!r} reads view {source.view!r}: {e}")
        views = tuple(sample.meta.get("views", ()))
        if views != transform.views:
            fail(_kind_problem(views, transform.views))
        if not transform.pose_only:
            holders = [sample.views[v] for v in views] if views else [sample]  # undecoded: decode_on "device" only
            if any(h.image is None and (h.image_bytes is None or transform.decodes_images) for h in holders):
                fail("no image (a pose-only sample; set pose_only=True)")
        if views and transform.pose_only and source.lifter_input == "stored":
            fail("a multi-view sample holds no heatmaps.npy: a stereo source's lifter_input is 'rendered'")
        return sample, views

    def _geometry(self, sample: Sample, views: tuple[str, ...], profile: Profile, rng: np.random.Generator,
                  fail: Callable[[str], NoReturn]) -> tuple[Geometry | None, list | None, np.ndarray | None,
                                                            np.ndarray | None]:
        """The sample's geometry resized to the model input and augmented by `profile`: mono -> (Geometry, None,
        None, None); multi-view -> (None, the rig's slots [(view, Geometry, (4, 4) extrinsics)], its device-frame
        pose3d (16, 3) and pose3d_mask (16,) (or None)). A ValueError of the augmentation fails the sample."""
        transform = self.transform
        size = transform.codec.image_size
        geo, slots, pose3d, mask = None, None, None, None
        try:
            if views:
                rig = RigGeometry.of(sample.cameras, {v: sample.views[v].kp2d for v in views}, sample.extrinsics,
                                     sample.pose3d, sample.pose3d_mask)
                for view_geo in rig.views.values():
                    _to_model_input(view_geo, size)
                rig_geometry(rig, profile, transform.augment, rng)
                slots = rig.slots()
                pose3d, mask = rig.pose()
            else:
                geo = Geometry(sample.camera, sample.kp2d, sample.pose3d, sample.pose3d_mask)
                _to_model_input(geo, size)
                if profile.geometry is not None:
                    profile.geometry(geo, transform.augment, rng)
        except ValueError as e:  # e.g. a rotation asked of a lens that is not radially symmetric
            fail(f"augmentation: {e}")
        return geo, slots, pose3d, mask

    def _fill_pose(self, row: int, pose3d: np.ndarray | None, mask: np.ndarray | None, source: SourceConfig) -> None:
        """Row `row`'s 3D labels: root3d (3,) and the root-relative pose3d (16, 3) with its pose3d_mask (16,) when
        the pose is there, the source uses 3D and the root is known; zeros (has_3d False) otherwise."""
        arrays = self.arrays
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

    def _fill_view(self, at: tuple[int, ...], geo: Geometry, holder: Sample | View, stored: np.ndarray | None,
                   camera: Camera, source: SourceConfig, rng: np.random.Generator,
                   corruption_rng: np.random.Generator | None, photometric: Photometric | None, profile: Profile,
                   fail: Callable[[str], NoReturn]) -> tuple[np.ndarray | None, np.ndarray | None]:
        """One view into its slot `at` ((row,) mono, (row, view) multi-view) once its geometry is done: the model
        input (`holder`'s image warped, then the photometric parts; pose-only: the stored heatmaps (`stored`, on the
        grid of the stored image of `camera`) warped, or detector-like maps rendered with `corruption_rng`), its
        kp2d and camera. Returns the view's camera-frame pose3d (16, 3) and pose3d_mask (16,) (or None)."""
        transform, arrays = self.transform, self.arrays
        kp2d, pose3d, mask = geo.labels()
        if transform.pose_only and source.lifter_input == "stored":
            h, size = transform.codec.heatmap_size, transform.codec.image_size
            if stored is None:
                fail("no heatmaps.npy (its source has lifter_input: stored; `egopose heatmaps` writes them)")
            if stored.shape[-1] != h:
                fail(f"heatmaps.npy is {stored.shape[-1]}x{stored.shape[-1]}, a {size} px model input takes {h}x{h}")
            geo.warp_heatmaps(stored, (camera.width, camera.height), out=arrays["input_heatmaps"][at])
        elif transform.pose_only:
            arrays["input_heatmaps"][at] = corrupt_heatmaps(kp2d, geo.camera, pose3d, transform.codec,
                                                            transform.corruption, corruption_rng)
        elif self.on_device:
            self._device_view(at, geo, holder, camera, rng, photometric, profile, fail)
        else:
            slot = arrays["image"][at]
            geo.warp(holder.image, out=slot)
            if photometric is not None and profile.photometric:
                photometric(slot, rng, keep_black=profile.keep_black)
        arrays["kp2d"][at] = kp2d
        arrays["camera_model"][at] = camera_vector(geo.camera, arrays["camera"][at])
        return pose3d, mask

    def _device_view(self, at: tuple[int, ...], geo: Geometry, holder: Sample | View, camera: Camera,
                     rng: np.random.Generator, photometric: Photometric | None, profile: Profile,
                     fail: Callable[[str], NoReturn]) -> None:
        """The device path's image of slot `at`: `holder`'s stored image (of `camera`) into it, resized to the model
        input when of another size, its `warp` (the geometry's affine after that resize) and `photometric` draw (the
        identity without one). An undecoded image (decode_on "device") is decoded here, unless it is a JPEG at the
        model input's size: then its bytes go to `jpeg` and the device decodes it into the slot."""
        size, arrays = self.transform.codec.image_size, self.arrays
        slot, image = arrays["image"][at], holder.image
        if image is None and holder.image_format == "jpg" and (camera.width, camera.height) == (size, size):
            self.jpeg[at[0] * self.images_per_row + (at[1] if len(at) > 1 else 0)] = holder.image_bytes
            arrays["warp"][at] = geo.affine[:2]
        else:
            if image is None and (image := decode_image(holder.image_bytes)) is None:
                fail(f"{holder.image_format} does not decode")
            if image.shape[:2] == (size, size):
                slot[...] = image
                arrays["warp"][at] = geo.affine[:2]
            else:
                cv2.resize(image, (size, size), dst=slot, interpolation=cv2.INTER_LINEAR)
                resize = np.concatenate([camera.resize_affine(size, size), [[0.0, 0.0, 1.0]]])
                arrays["warp"][at] = (geo.affine @ np.linalg.inv(resize))[:2]
        arrays["photometric"][at] = DEVICE_IDENTITY if photometric is None or not profile.photometric else \
            photometric.device_params(rng, size, profile.keep_black)

    def build(self) -> dict[str, Any]:
        """The Batch of the rows added so far (n of them; views of the buffers)."""
        n, arrays = self.count, self.arrays
        batch: dict[str, Any] = {k: torch.from_numpy(v[:n]) for k, v in arrays.items() if k not in self.tensors}
        batch.update({k: v[:n] for k, v in self.tensors.items()}, key=list(self.keys))
        if self.on_device:  # targets rendered on the device (data/device_augment.py)
            batch["heatmap_sigma"] = torch.full((n,), self.transform.codec.sigma, dtype=torch.float32)
            if "photometric" in arrays:
                batch["noise_seed"] = zlib.crc32(arrays["photometric"][:n].tobytes())
            if self.jpeg is not None:  # per image slot: (shard, bytes) or None
                batch["jpeg"] = [(self.shards[i // self.images_per_row], self.jpeg[i]) if i in self.jpeg else None
                                 for i in range(n * self.images_per_row)]
        else:
            _, weight = self.transform.codec.encode(arrays["kp2d"][:n], out=arrays["heatmaps"][:n])
            batch["joint_weight"] = torch.from_numpy(weight)
        if "image" in batch:
            batch["image"] = batch["image"].movedim(-1, -3)  # (..., S, S, 3) -> (..., 3, S, S), channels-last views
        if self.transform.views:
            batch["views"] = list(self.transform.views)
        return batch


def _to_model_input(geo: Geometry, size: int) -> None:
    """Resize a view's geometry to the size x size model input (nothing when it is that size)."""
    if (geo.camera.width, geo.camera.height) != (size, size):
        geo.resize(size, size)


def _kind_problem(views: tuple[str, ...], batch_views: tuple[str, ...]) -> str:
    """Why a sample of `views` (() mono) cannot go into a batch of `batch_views` (() mono)."""
    if not batch_views:  # a source whose first sample is mono, holding stereo ones further on
        return f"a multi-view sample (views {', '.join(views)}): these batches hold mono samples"
    if not views:
        return f"a mono sample: these batches hold multi-view samples (views {', '.join(batch_views)})"
    return f"views {', '.join(views)}: these batches hold views {', '.join(batch_views)}, in this order"
