"""EgoPoseDataModule: shard sets of Samples -> mixed, augmented, DDP-safe loaders of Batch dicts.

Training: one infinite stream per source (shards drawn with replacement, a shuffle buffer of raw
samples), sources drawn by weight, a fixed number of batches per epoch (`WebLoader.with_epoch(n)
.with_length(n)`). Every random choice (shard, buffer slot, source, augmentation, corruption) comes from
a numpy SeedSequence of (seed, rank, worker, batches drawn before this pass): ranks and workers differ,
epochs differ (each pass starts n batches later), a rerun repeats, and a resumed run continues from the
restored count (`state_dict` / `load_state_dict`, saved by Lightning in the checkpoint), so a resumed
epoch neither replays its start nor, with the length set, runs longer. Training workers are not
persistent (they must see the new pass's count). A bad training sample (decode, schema or geometry
error, damaged tar) is skipped with a warning naming shard and key and counted (`skipped`); a source
giving 1000 bad samples in a row raises.

Validation / test: every sample exactly once, in shard order, split over (rank, world size, worker) in
slots: by shard when there are at least as many shards as slots, else by sample index (each slot then
reads every shard's bytes and decodes only its own samples). Rank and world size come from
torch.distributed when it is initialised, else the RANK / WORLD_SIZE environment, else 0 / 1; they are
fixed when the loader is built, so spawned workers split correctly. Ranks may get different batch
counts (the lead's DDP setup tolerates it). A bad sample raises SampleError (shard, key, reason).

Batches are assembled inside the datasets (BatchBuilder: images warped straight into the batch buffer,
heatmap targets rendered per batch), so the DataLoaders run with batch_size=None.

Pose-only mode decodes no images; `input_heatmaps` are detector-like maps from the 2D labels
(corruption.py), deterministic per key outside training.
"""

from __future__ import annotations

import bisect
import math
import multiprocessing
import os
import warnings
import zlib
from dataclasses import dataclass
from typing import Any, Iterator, Literal

import lightning as L
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..camera import Camera, KannalaBrandt, Pinhole
from ..skeleton import NUM_HEATMAP_JOINTS, NUM_JOINTS, ROOT_IDX
from . import heatmaps as hm
from .augment import AugmentConfig, Geometry, Photometric, fisheye_geometry, topdown_geometry
from .batch import CAMERA_MODEL_IDS, CAMERA_PARAMS
from .corruption import CorruptionConfig, corrupt_heatmaps
from .sample import Sample, SampleError, decode
from .shards import expand_paths, iter_raw_samples

MAX_CONSECUTIVE_BAD = 1000


@dataclass
class SourceConfig:
    """One shard set. `shards`: files, directories, brace patterns or globs (shards.expand_paths)."""

    name: str
    shards: list[str]
    weight: float = 1.0
    augmentation: Literal["fisheye", "topdown", "none"] = "fisheye"
    use_3d: bool = True


def source_urls(cfg: SourceConfig) -> list[str]:
    """The shard files of a source; FileNotFoundError naming the source and the pattern that matched nothing."""
    try:
        urls = expand_paths(cfg.shards)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"source {cfg.name!r}: {e}") from None
    if not urls:
        raise FileNotFoundError(f"source {cfg.name!r}: no shards in {cfg.shards}")
    return urls


def dist_info() -> tuple[int, int]:
    """(rank, world size): torch.distributed if initialised, else env RANK / WORLD_SIZE, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _worker() -> tuple[int, int]:
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def camera_vector(camera: Camera, out: np.ndarray) -> int:
    """Camera -> model id (data/batch.py CAMERA_MODEL_IDS); its parameters are written into
    `out` (CAMERA_PARAMS,) float32."""
    out[:] = 0.0
    out[:4] = camera.fx, camera.fy, camera.cx, camera.cy
    if isinstance(camera, KannalaBrandt):
        out[4:8] = camera.k
    elif isinstance(camera, Pinhole):
        out[4:7], out[7:9] = camera.k, camera.p
    return CAMERA_MODEL_IDS[camera.model]


def shared_empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """Uninitialised tensor; inside a DataLoader worker in shared memory (as default_collate makes its
    batches), so sending it to the main process copies nothing."""
    if get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    elem = torch.empty(0, dtype=dtype)
    return elem.new(elem._typed_storage()._new_shared(math.prod(shape))).view(shape)


# -- samples -> batches ------------------------------------------------------------------------------
class SampleTransform:
    """What happens to every sample: model input and heatmap sizes, pose-only or images, augmentation
    (`train`: the profile of each sample's source) and corruption settings. Picklable (it travels to the
    DataLoader workers); `batch(capacity)` starts a BatchBuilder that applies it."""

    def __init__(self, image_size: int = 368, heatmap_size: int = 47, sigma: float = hm.DEFAULT_SIGMA,
                 pose_only: bool = False, augment: AugmentConfig | None = None,
                 corruption: CorruptionConfig | None = None, train: bool = False):
        self.image_size, self.heatmap_size, self.sigma = image_size, heatmap_size, sigma
        self.pose_only, self.train = pose_only, train
        self.augment = augment or AugmentConfig()
        self.corruption = corruption or CorruptionConfig()

    def batch(self, capacity: int) -> "BatchBuilder":
        return BatchBuilder(self, capacity)


class BatchBuilder:
    """Up to `capacity` samples -> one Batch (data/batch.py), written in place.

    `add` puts one sample in the next row: geometry (resize to the model input, augmentation), the image
    warped straight into its slot of the (capacity, H, W, 3) uint8 buffer and changed there by the
    photometric augmentation, the labels into preallocated arrays. `build` renders the heatmap targets of
    all rows at once and returns the Batch; its `image` is the (n, 3, H, W) channels-last view of the
    buffer (torch.channels_last: what GPU convolutions prefer; pinning and .to(device) keep it). Inside a
    DataLoader worker the image and heatmap buffers are in shared memory.
    """

    def __init__(self, transform: SampleTransform, capacity: int):
        n, s, h, k = capacity, transform.image_size, transform.heatmap_size, NUM_HEATMAP_JOINTS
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
            has_3d=np.zeros(n, bool), camera_model=np.zeros(n, np.int64), camera=np.zeros((n, CAMERA_PARAMS), np.float32),
            action=np.zeros(n, np.int64), source=np.zeros(n, np.int64))

    def __len__(self) -> int:
        return self.count

    def add(self, sample: Sample, source: SourceConfig, source_id: int, rng: np.random.Generator,
            photometric: Photometric | None = None) -> None:
        """Fill the next row from `sample`; SampleError (shard, key, reason) leaves the row free."""
        t, a, i = self.transform, self.arrays, self.count
        if i >= self.capacity:
            raise IndexError(f"batch is full ({self.capacity} samples)")
        shard = sample.extra.get("shard", "<memory>")
        if not t.pose_only and sample.image is None:
            raise SampleError(shard, sample.key, "no image (a pose-only sample; set pose_only=True)")
        geo = Geometry(sample.camera, sample.kp2d, sample.pose3d, sample.pose3d_mask)
        size = t.image_size
        try:
            if (geo.camera.width, geo.camera.height) != (size, size):
                geo.resize(size, size)
            if t.train and source.augmentation == "fisheye":
                fisheye_geometry(geo, t.augment.fisheye, rng)
            elif t.train and source.augmentation == "topdown":
                topdown_geometry(geo, t.augment.topdown, rng)
        except ValueError as e:  # e.g. a rotation asked of a lens that is not radially symmetric
            raise SampleError(shard, sample.key, f"augmentation: {e}") from None
        kp2d, pose3d, mask = geo.labels()
        if t.pose_only:
            crng = rng if t.train else np.random.default_rng(zlib.crc32(sample.key.encode()))
            a["input_heatmaps"][i] = corrupt_heatmaps(kp2d, geo.camera, pose3d, size, t.heatmap_size, t.sigma,
                                                      t.corruption, crng)
        else:
            slot = a["image"][i]
            geo.warp(sample.image, out=slot)
            if photometric is not None and t.train and source.augmentation != "none":
                photometric(slot, rng, keep_black=source.augmentation == "fisheye")
        a["kp2d"][i] = kp2d
        known = np.ones(NUM_JOINTS, bool) if mask is None else mask.astype(bool)
        has_3d = bool(pose3d is not None and source.use_3d and known[ROOT_IDX])
        if has_3d:
            root = pose3d[ROOT_IDX]
            a["root3d"][i] = root
            a["pose3d"][i] = np.where(known[:, None], pose3d - root, 0.0)
            a["pose3d_mask"][i] = known
        else:
            a["root3d"][i], a["pose3d"][i], a["pose3d_mask"][i] = 0.0, 0.0, 0.0
        a["has_3d"][i] = has_3d
        a["camera_model"][i] = camera_vector(geo.camera, a["camera"][i])
        category = sample.meta.get("action_category")
        a["action"][i] = -1 if category is None else int(category)
        a["source"][i] = source_id
        self.keys.append(sample.key)
        self.count += 1

    def build(self) -> dict[str, Any]:
        """The Batch of the rows added so far (n of them; views of the buffers)."""
        n, t, a = self.count, self.transform, self.arrays
        _, weight = hm.encode(a["kp2d"][:n], t.image_size, t.heatmap_size, t.sigma, out=a["heatmaps"][:n])
        batch: dict[str, Any] = {k: torch.from_numpy(v[:n]) for k, v in a.items() if k not in self.tensors}
        batch.update({k: v[:n] for k, v in self.tensors.items()}, joint_weight=torch.from_numpy(weight),
                     key=list(self.keys))
        if "image" in batch:
            batch["image"] = batch["image"].permute(0, 3, 1, 2)
        return batch


# -- training: weighted mix of infinite streams ------------------------------------------------------
class MixedTrainStream(IterableDataset):
    """Infinite stream of batches of `batch_size` transformed samples drawn from `sources` by weight.

    `start` (batches drawn before this pass) enters the seed with (seed, rank, worker); `skipped` is a
    shared counter per source (multiprocessing Array) or None.
    """

    def __init__(self, sources: list[tuple[int, SourceConfig, list[str]]], transform: SampleTransform,
                 batch_size: int, seed: int = 0, rank: int = 0, shuffle_buffer: int = 1000, skipped=None):
        self.sources, self.transform, self.batch_size = sources, transform, batch_size
        self.seed, self.rank = seed, rank
        self.shuffle_buffer, self.skipped, self.start = shuffle_buffer, skipped, 0
        weights = np.array([s.weight for _, s, _ in sources], np.float64)
        if len(weights) == 0 or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"training sources need non-negative weights with a positive sum, got {weights}")
        self.cumulative = (np.cumsum(weights) / weights.sum()).tolist()  # source i: uniform draw below entry i

    def _raw_stream(self, urls: list[str], name: str, index: int, rng: np.random.Generator) -> Iterator[dict]:
        """Raw samples of shards drawn with replacement, through a shuffle buffer."""
        buffer: list[dict] = []
        failed_in_a_row = 0
        while True:
            url = urls[int(rng.integers(len(urls)))]
            try:
                for raw in iter_raw_samples(url):
                    failed_in_a_row = 0
                    if self.shuffle_buffer <= 1:
                        yield raw
                    elif len(buffer) < self.shuffle_buffer:
                        buffer.append(raw)
                    else:
                        i = int(rng.integers(len(buffer)))
                        buffer[i], raw = raw, buffer[i]
                        yield raw
            except SampleError as e:  # damaged tar: the rest of this shard is lost, count it once
                self._count(index, name, e)
                failed_in_a_row += 1
                if failed_in_a_row >= MAX_CONSECUTIVE_BAD:
                    raise RuntimeError(f"source {name!r}: {failed_in_a_row} damaged shards in a row, last: {e}") from e

    def _count(self, index: int, name: str, error: Exception) -> None:
        total = None
        if self.skipped is not None:
            with self.skipped.get_lock():
                self.skipped[index] += 1
                total = self.skipped[index]
        warnings.warn(f"skipped bad training sample of source {name!r} (skipped so far: {total}): {error}",
                      RuntimeWarning, stacklevel=2)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker, _ = _worker()
        root = np.random.SeedSequence([self.seed, self.rank, worker, self.start])
        mix_seq, aug_seq, photo_seq, *source_seqs = root.spawn(3 + len(self.sources))
        mix_rng, aug_rng = np.random.default_rng(mix_seq), np.random.default_rng(aug_seq)
        photometric = None if self.transform.pose_only else \
            Photometric(self.transform.augment.photometric, seed=int(photo_seq.generate_state(1)[0]))
        streams = [self._raw_stream(urls, cfg.name, i, np.random.default_rng(seq))
                   for (i, (_, cfg, urls)), seq in zip(enumerate(self.sources), source_seqs)]
        bad_in_a_row = [0] * len(self.sources)
        while True:
            batch = self.transform.batch(self.batch_size)
            while len(batch) < self.batch_size:
                i = min(bisect.bisect_right(self.cumulative, mix_rng.random()), len(self.sources) - 1)
                source_id, cfg, _ = self.sources[i]
                raw = next(streams[i])
                try:
                    batch.add(decode(raw, decode_images=not self.transform.pose_only), cfg, source_id, aug_rng,
                              photometric)
                except SampleError as e:
                    self._count(i, cfg.name, e)
                    bad_in_a_row[i] += 1
                    if bad_in_a_row[i] >= MAX_CONSECUTIVE_BAD:
                        raise RuntimeError(f"source {cfg.name!r}: {MAX_CONSECUTIVE_BAD} bad samples in a row, "
                                           f"last: {e}") from e
                    continue
                bad_in_a_row[i] = 0
            yield batch.build()


class TrainLoader:
    """A fixed number of batches per pass from a MixedTrainStream; counts batches drawn (the seed of
    the next pass). Iterable with a length, as Lightning wants."""

    def __init__(self, dataset: MixedTrainStream, batches: int, start: int = 0, **loader_kwargs):
        self.dataset, self.batches, self.drawn, self.loader_kwargs = dataset, batches, start, loader_kwargs

    def __len__(self) -> int:
        return self.batches

    def __iter__(self):
        self.dataset.start = self.drawn  # pickled into this pass's (non-persistent) workers
        loader = wds.WebLoader(self.dataset, **self.loader_kwargs).with_epoch(self.batches)
        with warnings.catch_warnings():  # "with_length only sets __len__": that is what we want
            warnings.simplefilter("ignore", UserWarning)
            loader = loader.with_length(self.batches)
        for batch in loader:
            self.drawn += 1
            yield batch


# -- validation / test: every sample once ------------------------------------------------------------
class OrderedSamples(IterableDataset):
    """Every sample of the ordered shard list exactly once over (rank, world_size, DataLoader worker),
    in batches of `batch_size` (the last of each worker may be smaller)."""

    def __init__(self, shards: list[tuple[int, SourceConfig, str]], transform: SampleTransform, batch_size: int,
                 rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.shards, self.transform, self.batch_size = shards, transform, batch_size
        self.rank, self.world_size = rank, world_size

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker, workers = _worker()
        slots, slot = self.world_size * workers, self.rank * workers + worker
        by_shard = len(self.shards) >= slots
        index = 0
        rng = np.random.default_rng(0)  # unused outside training (no augmentation)
        batch = self.transform.batch(self.batch_size)
        for n, (source_id, cfg, url) in enumerate(self.shards):
            if by_shard and n % slots != slot:
                continue
            for raw in iter_raw_samples(url):
                mine = by_shard or index % slots == slot
                index += 1
                if mine:
                    batch.add(decode(raw, url, decode_images=not self.transform.pose_only), cfg, source_id, rng)
                    if len(batch) == self.batch_size:
                        yield batch.build()
                        batch = self.transform.batch(self.batch_size)
        if len(batch):
            yield batch.build()


# -- the datamodule ----------------------------------------------------------------------------------
class EgoPoseDataModule(L.LightningDataModule):
    """Sources + weights -> Batch loaders (data/batch.py) for the heatmap, lifting and end-to-end stages.

    Args:
        train_sources / val_sources / test_sources: shard sets (test falls back to val when None).
        batch_size: samples per batch (val/test too unless eval_batch_size).
        num_workers: DataLoader workers per rank.
        image_size: model input side in px (stored images are resized, camera and 2D with them).
        heatmap_size: heatmap side (4 * ceil(image_size / 32) - 1 for the paper's head: 368 -> 47).
        sigma: heatmap Gaussian sigma in heatmap pixels.
        batches_per_epoch: training batches per epoch (per rank).
        pose_only: no images; `input_heatmaps` rendered from 2D with `corruption`.
        augment / corruption: probabilities and ranges of each part.
        shuffle_buffer: raw samples held per training source and worker for shuffling.
        seed: base seed of every training random choice.
    """

    def __init__(self, train_sources: list[SourceConfig] | None = None, val_sources: list[SourceConfig] | None = None,
                 test_sources: list[SourceConfig] | None = None, batch_size: int = 16, num_workers: int = 4,
                 image_size: int = 368, heatmap_size: int = 47, sigma: float = hm.DEFAULT_SIGMA,
                 batches_per_epoch: int = 1000, pose_only: bool = False,
                 augment: AugmentConfig = AugmentConfig(), corruption: CorruptionConfig = CorruptionConfig(),
                 shuffle_buffer: int = 1000, seed: int = 0, eval_batch_size: int | None = None,
                 pin_memory: bool = False):
        super().__init__()
        self.train_sources = list(train_sources or [])
        self.val_sources = list(val_sources or [])
        self.test_sources = list(test_sources) if test_sources is not None else None
        self.batch_size, self.num_workers = batch_size, num_workers
        self.eval_batch_size = eval_batch_size or batch_size
        self.image_size, self.heatmap_size, self.sigma = image_size, heatmap_size, sigma
        self.batches_per_epoch, self.pose_only = batches_per_epoch, pose_only
        self.augment, self.corruption = augment, corruption
        self.shuffle_buffer, self.seed, self.pin_memory = shuffle_buffer, seed, pin_memory
        names: list[str] = []
        for cfg in self.train_sources + self.val_sources + (self.test_sources or []):
            if cfg.name not in names:
                names.append(cfg.name)
        self.source_names = names  # `source` ids in batches index this list
        self._batches_drawn = 0
        self._train_loader: TrainLoader | None = None
        self._skipped = None

    # -- pieces ----------------------------------------------------------------------------------
    def transform(self, train: bool) -> SampleTransform:
        return SampleTransform(self.image_size, self.heatmap_size, self.sigma, self.pose_only,
                               self.augment, self.corruption, train)

    def _loader_kwargs(self) -> dict[str, Any]:
        """The datasets yield whole batches (BatchBuilder), so the loaders do no batching."""
        return dict(batch_size=None, num_workers=self.num_workers, pin_memory=self.pin_memory,
                    persistent_workers=False)

    @property
    def skipped(self) -> dict[str, int]:
        """Bad training samples skipped so far, per source name (all workers of this rank)."""
        if self._skipped is None:
            return {cfg.name: 0 for cfg in self.train_sources}
        return {cfg.name: int(n) for cfg, n in zip(self.train_sources, self._skipped)}

    def train_dataset(self, rank: int | None = None) -> MixedTrainStream:
        if not self.train_sources:
            raise ValueError("EgoPoseDataModule: no train_sources configured")
        rank = dist_info()[0] if rank is None else rank
        sources = [(self.source_names.index(c.name), c, source_urls(c)) for c in self.train_sources]
        if self._skipped is None:
            self._skipped = multiprocessing.Array("q", len(sources))
        return MixedTrainStream(sources, self.transform(train=True), self.batch_size, self.seed, rank,
                                self.shuffle_buffer, self._skipped)

    def eval_dataset(self, sources: list[SourceConfig], rank: int | None = None,
                     world_size: int | None = None) -> OrderedSamples:
        r, w = dist_info()
        rank, world_size = (r if rank is None else rank), (w if world_size is None else world_size)
        shards = [(self.source_names.index(c.name), c, url) for c in sources for url in source_urls(c)]
        return OrderedSamples(shards, self.transform(train=False), self.eval_batch_size, rank, world_size)

    # -- Lightning hooks -------------------------------------------------------------------------
    def train_dataloader(self) -> TrainLoader:
        self._train_loader = TrainLoader(self.train_dataset(), self.batches_per_epoch, self.state_dict()["batches_drawn"],
                                         **self._loader_kwargs())
        return self._train_loader

    def _eval_loader(self, sources: list[SourceConfig]) -> DataLoader:
        return DataLoader(self.eval_dataset(sources), **self._loader_kwargs())

    def val_dataloader(self) -> DataLoader:
        if not self.val_sources:
            raise ValueError("EgoPoseDataModule: no val_sources configured")
        return self._eval_loader(self.val_sources)

    def test_dataloader(self) -> DataLoader:
        sources = self.test_sources if self.test_sources is not None else self.val_sources
        if not sources:
            raise ValueError("EgoPoseDataModule: no test_sources (or val_sources) configured")
        return self._eval_loader(sources)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()

    def state_dict(self) -> dict[str, Any]:
        """Training batches drawn so far on this rank: the next pass's seed (resume continues there)."""
        drawn = self._train_loader.drawn if self._train_loader is not None else self._batches_drawn
        return {"batches_drawn": int(drawn)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._batches_drawn = int(state.get("batches_drawn", 0))
        if self._train_loader is not None:
            self._train_loader.drawn = self._batches_drawn
