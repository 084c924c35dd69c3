"""EgoPoseDataModule: shard sets of Samples -> mixed, augmented, DDP-safe loaders of Batch dicts.

Training: the weighted, seeded mix of streams.py, a fixed number of batches per epoch; the count of
batches drawn is the seed of the next pass and is saved by Lightning in the checkpoint (`state_dict` /
`load_state_dict`), so a resumed run continues the stream where it stopped. Validation / test: every
sample exactly once over ranks and workers (streams.OrderedSamples). The datasets yield whole batches
(batching.py), so the DataLoaders run with batch_size=None. The heatmap side follows from the model
input side (heatmaps.HeatmapCodec).

Under DDP with `split_epoch_over_ranks` (the default) `batches_per_epoch` counts one device's batches: each of the
N ranks draws ceil(batches_per_epoch / N) batches per epoch, so an epoch covers the same number of samples at any
world size, in N times fewer steps; without it each rank draws batches_per_epoch, so epochs, validation and
checkpoints fall on the same global steps at any N (N times the samples). The stages scale the learning rate for
the N-times larger global batch by their optim.lr_scaling rule (stages/base.py).
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence
from typing import Any, Literal

import cv2
import lightning as L
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import DataLoader

from .. import processes
from ..errors import InputError
from .augment import AugmentConfig
from .batching import SampleTransform
from .corruption import CorruptionConfig
from .heatmaps import DEFAULT_SIGMA, HeatmapCodec
from .shards import is_url
from .sources import SourceConfig, run_views, source_urls
from .streams import MixedTrainStream, OrderedSamples, StreamPosition, TrainLoader, WorkerLoader, dist_info


class EgoPoseDataModule(L.LightningDataModule):
    """Sources + weights -> Batch loaders (data/batch.py) for the heatmap, lifting and end-to-end stages.

    A loader's sources are all mono or all multi-view (stereo, with the same views): mixed, its loader is refused
    when built (streams.run_views names them). Multi-view sources give multi-view batches (data/batch.py: a view
    axis after the batch axis, 3D in the device frame), pose-only too (with lifter_input "rendered": such samples
    hold no heatmaps.npy).

    Args:
        train_sources / val_sources / test_sources: shard sets (test falls back to val when None).
        batch_size: samples per batch (val/test too unless eval_batch_size).
        num_workers: DataLoader workers per rank.
        image_size: model input side in px (stored images are resized, camera and 2D with them); the
            heatmap side follows from it (heatmaps.heatmap_size_for: 368 -> 47).
        sigma: heatmap Gaussian sigma in heatmap pixels.
        batches_per_epoch: training batches per epoch on one device; under DDP each of N ranks draws
            ceil(batches_per_epoch / N) (rank_batches_per_epoch), or batches_per_epoch without
            split_epoch_over_ranks.
        split_epoch_over_ranks: True (default): an epoch holds the same samples at any world size; False: the
            same steps (the schedule in global steps does not shrink with N).
        pose_only: no images; `input_heatmaps` rendered from 2D with `corruption`, or the stored
            heatmaps.npy of a source with lifter_input "stored".
        augment / corruption: probabilities and ranges of each part.
        shuffle_buffer: raw samples held per training source and worker for shuffling.
        open_shards: training shards read at once per source and worker, their samples interleaved (a shard
            holds one subject or sequence: batches then mix up to this many; benchmarks/batch_mixing.py).
        seed: base seed of every training random choice.
        pin_memory: pinned host batches; None (default): on when the trainer's device is a CUDA GPU.
        persistent_workers: loader workers started once per loader and kept across epochs and validations (True,
            the default) instead of forked again for every pass; the batches are the same either way.
        augment_on: "host" (default): the workers augment the images and render the heatmap targets; "device":
            they only decode (and make every draw and the label, camera and 3D updates), the stages'
            on_after_batch_transfer warps, changes and renders on the device (data/device_augment.py; no JPEG
            re-compression, no albumentations transforms; docs/training.md says when to choose which).
        decode_on: "worker" (default): the workers decode every image; "device" (with augment_on "device" only):
            they leave each JPEG stored at the model input's size undecoded and the device decodes it
            (torchvision.io.decode_jpeg: nvjpeg on a GPU); other images are still decoded in the workers.
    """

    def __init__(self, train_sources: list[SourceConfig] | None = None, val_sources: list[SourceConfig] | None = None,
                 test_sources: list[SourceConfig] | None = None, batch_size: int = 16, num_workers: int = 4,
                 image_size: int = 368, sigma: float = DEFAULT_SIGMA, batches_per_epoch: int = 1000,
                 pose_only: bool = False,
                 augment: AugmentConfig = AugmentConfig(), corruption: CorruptionConfig = CorruptionConfig(),
                 shuffle_buffer: int = 1000, seed: int = 0, eval_batch_size: int | None = None,
                 pin_memory: bool | None = None, open_shards: int = 16,
                 augment_on: Literal["host", "device"] = "host", split_epoch_over_ranks: bool = True,
                 persistent_workers: bool = True, decode_on: Literal["worker", "device"] = "worker"):
        super().__init__()
        if augment_on not in ("host", "device"):
            raise InputError(f"data.augment_on must be 'host' or 'device', got {augment_on!r}")
        if augment_on == "device" and augment.albumentations:
            raise InputError("data.augment.albumentations runs on the host only: with data.augment_on: device, "
                             "leave it empty (or use augment_on: host)")
        if decode_on not in ("worker", "device"):
            raise InputError(f"data.decode_on must be 'worker' or 'device', got {decode_on!r}")
        if decode_on == "device" and augment_on != "device":
            raise InputError("data.decode_on: device needs data.augment_on: device (the host path augments decoded "
                             "images in the workers)")
        self.augment_on, self.decode_on = augment_on, decode_on
        self.train_sources = list(train_sources or [])
        self.val_sources = list(val_sources or [])
        self.test_sources = list(test_sources) if test_sources is not None else None
        self.batch_size, self.num_workers, self.persistent_workers = batch_size, num_workers, persistent_workers
        self.eval_batch_size = eval_batch_size or batch_size
        self.codec = HeatmapCodec(image_size, sigma)
        self.batches_per_epoch, self.pose_only = batches_per_epoch, pose_only
        self.split_epoch_over_ranks = split_epoch_over_ranks
        self.augment, self.corruption = augment, corruption
        self.shuffle_buffer, self.seed, self.pin_memory = shuffle_buffer, seed, pin_memory
        self.open_shards = open_shards
        names: list[str] = []
        for cfg in self.train_sources + self.val_sources + (self.test_sources or []):
            if cfg.name not in names:
                names.append(cfg.name)
        self.source_names = names  # `source` ids in batches index this list
        self.position = StreamPosition()  # the checkpoint state, advanced by the training loader
        self._train_loader: TrainLoader | None = None
        self._skipped = None

    @property
    def image_size(self) -> int:
        """Model input side (px)."""
        return self.codec.image_size

    @property
    def heatmap_size(self) -> int:
        """Heatmap side, derived from image_size."""
        return self.codec.heatmap_size

    @property
    def sigma(self) -> float:
        """Heatmap Gaussian sigma (heatmap px)."""
        return self.codec.sigma

    # -- pieces ----------------------------------------------------------------------------------
    def transform(self, train: bool, views: Sequence[str] = ()) -> SampleTransform:
        """The SampleTransform of a training (`train`) or evaluation loader; `views`: a multi-view run's views."""
        return SampleTransform(self.codec, self.pose_only, self.augment, self.corruption, train, views,
                               self.augment_on, self.decode_on)

    def _views(self, sources: list[tuple[SourceConfig, list[str]]]) -> tuple[str, ...]:
        """The views of a loader's (config, shard urls) sources (streams.run_views); InputError naming the
        multi-view sources that ask pose-only mode for stored heatmaps (such samples hold none)."""
        views = run_views(sources)
        stored = [repr(c.name) for c, _ in sources if c.lifter_input == "stored"]
        if views and self.pose_only and stored:
            raise InputError(f"sources {', '.join(stored)} have lifter_input: stored, but multi-view (stereo) samples "
                             "hold no heatmaps.npy: use lifter_input: rendered")
        return views

    def _loader_kwargs(self) -> dict[str, Any]:
        """The datasets yield whole batches (BatchBuilder), so the loaders do no batching."""
        pin = self.pin_memory
        if pin is None:
            pin = self.trainer is not None and self.trainer.strategy.root_device.type == "cuda"
        if self.num_workers > 0:
            # one OpenCV thread in the workers (they are the parallelism), set before they fork: cv2.setNumThreads
            # inside a forked worker waits for the parent's OpenCV pool threads, which fork does not copy (a hang
            # seen in a resumed DDP run); the main process does no OpenCV work of its own when workers load
            cv2.setNumThreads(1)
        return dict(batch_size=None, num_workers=self.num_workers, pin_memory=pin,
                    persistent_workers=self.persistent_workers and self.num_workers > 0,
                    worker_init_fn=loader_worker_init(self.num_workers))

    @property
    def rank_batches_per_epoch(self) -> int:
        """Training batches per epoch on this rank: ceil(batches_per_epoch / world size), or batches_per_epoch
        without split_epoch_over_ranks."""
        ranks = dist_info()[1] if self.split_epoch_over_ranks else 1
        return math.ceil(self.batches_per_epoch / ranks)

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
        views = self._views([(c, urls) for _, c, urls in sources])
        if self._skipped is None:
            self._skipped = multiprocessing.Array("q", len(sources))
        return MixedTrainStream(sources, self.transform(True, views), self.batch_size, self.seed, rank,
                                self.shuffle_buffer, self._skipped, self.open_shards)

    def eval_dataset(self, sources: list[SourceConfig], rank: int | None = None,
                     world_size: int | None = None) -> OrderedSamples:
        r, w = dist_info()
        rank, world_size = (r if rank is None else rank), (w if world_size is None else world_size)
        named = [(c, source_urls(c)) for c in sources]
        views = self._views(named)
        shards = [(self.source_names.index(c.name), c, url) for c, urls in named for url in urls]
        return OrderedSamples(shards, self.transform(False, views), self.eval_batch_size, rank, world_size)

    # -- Lightning hooks -------------------------------------------------------------------------
    def train_dataloader(self) -> TrainLoader:
        self._train_loader = TrainLoader(self.train_dataset(), self.rank_batches_per_epoch, self.position,
                                         **self._loader_kwargs())
        return self._train_loader

    def _eval_loader(self, sources: list[SourceConfig]) -> DataLoader:
        """A warning when the shards do not split evenly over the ranks x workers that read them; an InputError
        when there are fewer URL shards than readers (every reader would download every shard, each epoch)."""
        dataset = self.eval_dataset(sources)
        shards, readers = len(dataset.shards), dataset.world_size * max(1, self.num_workers)
        remote = sum(is_url(url) for _, _, url in dataset.shards)
        if remote and shards < readers:
            raise InputError(f"{shards} evaluation shards ({remote} of them URLs) over {dataset.world_size} rank(s) x "
                             f"{max(1, self.num_workers)} worker(s) = {readers} readers: every reader would download "
                             f"every shard; write the set as a multiple of {readers} shards" +
                             (f", or give --data.num_workers {shards // dataset.world_size} (or fewer)"
                              if shards >= dataset.world_size else ""))
        if shards % readers:
            why = ("fewer shards than readers: every reader reads every shard's bytes" if shards < readers
                   else "some readers get one shard more than others")
            rank_zero_warn(f"{shards} evaluation shards over {dataset.world_size} rank(s) x {max(1, self.num_workers)}"
                           f" worker(s) = {readers} readers: {why}; a multiple of {readers} shards (or fewer "
                           "workers) splits evenly")
        return WorkerLoader(dataset, **self._loader_kwargs())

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

    def teardown(self, stage: str) -> None:
        """The training loader's persistent workers end with the fit (Lightning shuts down the evaluation loaders'
        own): an experiment runs many fits in one process."""
        if self._train_loader is not None:
            self._train_loader.close()

    def state_dict(self) -> dict[str, Any]:
        """Training batches drawn so far on this rank and where the current pass began: a resume finishes that pass
        with the batches an uninterrupted run would draw, then starts the next at the count (streams.py)."""
        return {"batches_drawn": self.position.drawn, "pass_start": self.position.pass_start}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """A checkpoint from before `pass_start` was saved resumes at a new pass. InputError naming the key for a
        count that is not a non-negative integer, or a pass that would begin after the batches drawn."""
        def count(key: str, default: int) -> int:
            value = state.get(key, default)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"the checkpoint's EgoPoseDataModule state {key!r} must be a non-negative integer "
                                 f"(batches), got {value!r}")
            return value

        drawn = count("batches_drawn", 0)
        start = count("pass_start", drawn)
        if start > drawn:
            raise InputError(f"the checkpoint's EgoPoseDataModule state has pass_start {start} after batches_drawn "
                             f"{drawn}: a pass begins at or before the batches drawn")
        self.position.drawn, self.position.pass_start = drawn, start


def loader_worker_init(num_workers: int) -> Callable[[int], None] | None:
    """The worker_init_fn of a DataLoader with `num_workers` workers started from this process: init_loader_worker
    bound to its pid; None without workers."""
    return functools.partial(init_loader_worker, parent=os.getpid()) if num_workers > 0 else None


def init_loader_worker(worker_id: int, parent: int) -> None:
    """Every DataLoader worker dies with the process that started it (`parent`, processes.end_with_parent) and
    ignores SIGUSR1 and, in a command that trains, SIGTERM: SLURM signals every process of the job (time limit,
    preemption), the rank stops at an agreed step after saving (training/slurm.py SlurmRequeue) and still needs its
    workers until then. In a command that stops at SIGTERM at once (processes.stop_at_sigterm) they end with it."""
    processes.end_with_parent(parent)
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL if processes.sigterm_ends_workers else signal.SIG_IGN)
