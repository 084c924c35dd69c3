"""Shard sets -> iterable datasets of Batch dicts: a seeded weighted training mix and exact eval passes.

Training (MixedTrainStream, TrainLoader): one infinite stream per source (several shards open at once and
interleaved, drawn in shuffled cycles, then a shuffle buffer of raw samples: near-iid batches from shards of
one subject or sequence each), sources drawn by weight, a fixed number of batches per pass
(TrainLoader: n batches of one DataLoader). Every random choice (shard, buffer slot, source, augmentation,
corruption) comes from a numpy SeedSequence of (seed, rank, worker, batches drawn before this pass): ranks and
workers differ, passes differ (each starts n batches later), a rerun repeats. A run that restores the count at
a pass's end starts the next pass there; one restored inside a pass (a checkpoint between epoch ends) seeds that
pass again and its workers discard the batches already trained on (their loading is repeated, no training), so
the resumed run trains on the uninterrupted run's batches. The pass's start and skip sit in shared memory
(pass_position), so persistent workers read them as each pass starts (TrainLoader keeps one DataLoader).
A bad training sample (decode, schema or geometry error, damaged tar) is skipped with a
warning naming shard and key and counted (`skipped`); a source giving MAX_CONSECUTIVE_BAD bad samples in a row
raises. A source whose shards hold no sample at all is an error when its dataset is built (source_urls), in
training and evaluation alike. A run's sources are all mono or all multi-view (stereo) with the same views
(run_views): its batches hold one kind (batching.py).

Validation / test (OrderedSamples): every sample exactly once, in shard order, split over (rank, world
size, worker) in slots: by shard when there are at least as many shards as slots, else by sample index
(each slot then reads every shard's bytes and decodes only its own samples). Rank and world size come
from `dist_info` when the dataset is built, so spawned workers split correctly. Ranks may get different
batch counts. A bad sample raises SampleError (shard, key, reason).
"""

from __future__ import annotations

import bisect
import itertools
import multiprocessing
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import InputError
from .augment import Photometric
from .batching import SampleTransform
from .sample import SampleError, decode
from .shards import iter_raw_samples
from .sources import SourceConfig

MAX_CONSECUTIVE_BAD = 1000


def dist_info() -> tuple[int, int]:
    """(rank, world size): torch.distributed if initialised, else env RANK / WORLD_SIZE, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def loader_worker() -> tuple[int, int]:
    """(DataLoader worker id, workers): (0, 1) in the main process."""
    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


class MixedTrainStream(IterableDataset):
    """Infinite stream of batches of `batch_size` transformed samples drawn from `sources` by weight.

    `sources`: (source id, config, shard urls) each. `pass_position`'s start (batches drawn before this pass) enters
    the seed with (seed, rank, worker); `skipped` is a shared counter per source (multiprocessing Array) or None;
    `open_shards`: shards read at once per source and worker, interleaved (_raw_stream).
    """

    def __init__(self, sources: list[tuple[int, SourceConfig, list[str]]], transform: SampleTransform,
                 batch_size: int, seed: int = 0, rank: int = 0, shuffle_buffer: int = 1000, skipped=None,
                 open_shards: int = 16):
        if open_shards < 1:
            raise InputError(f"open_shards must be >= 1, got {open_shards}")
        self.sources, self.transform, self.batch_size = sources, transform, batch_size
        self.seed, self.rank, self.open_shards = seed, rank, open_shards
        self.shuffle_buffer, self.skipped = shuffle_buffer, skipped
        self._pass = multiprocessing.RawArray("q", 2)  # (start, skip), shared with the workers, persistent ones too
        weights = np.array([s.weight for _, s, _ in sources], np.float64)
        if len(weights) == 0 or (weights < 0).any() or weights.sum() <= 0:  # each finite: SourceConfig
            named = ", ".join(f"{s.name!r}: {s.weight}" for _, s, _ in sources)
            raise InputError(f"training sources need non-negative weights with a positive sum, got {{{named}}}")
        self.cumulative = (np.cumsum(weights) / weights.sum()).tolist()  # source i: uniform draw below entry i

    def _raw_stream(self, urls: list[str], name: str, index: int, rng: np.random.Generator) -> Iterator[dict]:
        """Raw samples interleaved from `open_shards` shards at a time (each next sample from a uniformly drawn
        open shard; an exhausted shard is replaced by the next of a shuffled cycle over `urls`, so the open
        shards are distinct while there are enough), then through a shuffle buffer. A shard holds one subject
        or consecutive frames of one sequence: reading one at a time gives batches of one or two of them."""
        cycle: list[str] = []
        open_: list[Iterator[dict]] = []
        buffer: list[dict] = []
        failed_in_a_row = 0

        def next_shard() -> Iterator[dict]:
            if not cycle:
                cycle.extend(urls[i] for i in rng.permutation(len(urls)))
            return iter_raw_samples(cycle.pop())

        while True:
            while len(open_) < min(self.open_shards, len(urls)):
                open_.append(next_shard())
            slot = int(rng.integers(len(open_)))
            try:
                raw = next(open_[slot])
                failed_in_a_row = 0
            except StopIteration:
                open_[slot] = next_shard()
                continue
            except SampleError as e:  # damaged tar: the rest of this shard is lost, count it once
                open_[slot] = next_shard()
                self._count(index, name, e)
                failed_in_a_row += 1
                if failed_in_a_row >= MAX_CONSECUTIVE_BAD:
                    raise InputError(f"source {name!r}: {failed_in_a_row} damaged shards in a row, last: {e}") from e
                continue
            if self.shuffle_buffer <= 1:
                yield raw
            elif len(buffer) < self.shuffle_buffer:
                buffer.append(raw)
            else:
                slot = int(rng.integers(len(buffer)))
                buffer[slot], raw = raw, buffer[slot]
                yield raw

    def _count(self, index: int, name: str, error: Exception) -> None:
        total = None
        if self.skipped is not None:
            with self.skipped.get_lock():
                self.skipped[index] += 1
                total = self.skipped[index]
        warnings.warn(f"skipped bad training sample of source {name!r} (skipped so far: {total}): {error}",
                      RuntimeWarning, stacklevel=2)

    @property
    def pass_position(self) -> tuple[int, int]:
        """(start, skip) of this pass, read by each worker when its pass begins: the batches drawn before the pass
        (this rank), and those at its start that a resumed run already trained on (made and discarded)."""
        return self._pass[0], self._pass[1]

    @pass_position.setter
    def pass_position(self, position: tuple[int, int]) -> None:
        self._pass[0], self._pass[1] = position

    def __iter__(self) -> Iterator[dict[str, Any]]:
        """This worker's batches of the pass. The DataLoader takes batch j of a pass from worker j % workers, so a
        pass resumed after `skip` batches has worker w play worker (w + skip) % workers of the whole pass (its seed
        and its batches), less the ones among the first `skip`."""
        worker, workers = loader_worker()
        start, skip = self.pass_position
        role = (worker + skip) % workers
        batches = self._batches(np.random.SeedSequence([self.seed, self.rank, role, start]))
        yield from itertools.islice(batches, len(range(role, skip, workers)), None)

    def _batches(self, root: np.random.SeedSequence) -> Iterator[dict[str, Any]]:
        """One worker's infinite stream of built batches, every draw from `root`."""
        mix_seq, aug_seq, photo_seq, *source_seqs = root.spawn(3 + len(self.sources))
        mix_rng, aug_rng = np.random.default_rng(mix_seq), np.random.default_rng(aug_seq)
        photometric = None if self.transform.pose_only else \
            Photometric(self.transform.augment.photometric, int(photo_seq.generate_state(1)[0]),
                        self.transform.augment.albumentations)
        streams = [self._raw_stream(urls, cfg.name, index, np.random.default_rng(seq))
                   for (index, (_, cfg, urls)), seq in zip(enumerate(self.sources), source_seqs)]
        bad_in_a_row = [0] * len(self.sources)
        while True:
            batch = self.transform.batch(self.batch_size)
            while len(batch) < self.batch_size:
                index = min(bisect.bisect_right(self.cumulative, mix_rng.random()), len(self.sources) - 1)
                source_id, cfg, _ = self.sources[index]
                raw = next(streams[index])
                try:
                    batch.add(decode(raw, decode_images=self.transform.decodes_images), cfg, source_id, aug_rng,
                              photometric)
                except SampleError as e:
                    self._count(index, cfg.name, e)
                    bad_in_a_row[index] += 1
                    if bad_in_a_row[index] >= MAX_CONSECUTIVE_BAD:
                        raise InputError(f"source {cfg.name!r}: {MAX_CONSECUTIVE_BAD} bad samples in a row, "
                                         f"last: {e}") from e
                    continue
                bad_in_a_row[index] = 0
            yield batch.build()


class WorkerLoader(DataLoader):
    """A DataLoader whose worker processes end as soon as a pass raises or is left early (persistent workers: on
    `close` or a raise), not when the garbage collector reaches its iterator. torch ends them in the iterator's
    finaliser; an iterator collected in a reference cycle (an exception's traceback makes one) is finalised after its
    queues, whose own finalisers closed them first: the workers never get the message to stop and each costs
    torch's two 5 s joins, a 10-40 s stall of some later, unrelated collection (a notebook, an experiment)."""

    def __iter__(self):
        iterator = super().__iter__()
        try:
            yield from iterator
        except GeneratorExit:  # left early: persistent workers stay for the next pass
            if not self.persistent_workers:
                end_workers(iterator)
            raise
        except BaseException:
            end_workers(iterator)
            if self.persistent_workers:
                self._iterator = None  # the next pass starts new workers
            raise

    def close(self) -> None:
        """End persistent workers now (the next pass starts new ones)."""
        # torch keeps a persistent-workers iterator in the private `_iterator` (no public handle; checked by
        # tests/unit/test_dependency_apis.py)
        if self._iterator is not None:
            end_workers(self._iterator)
            self._iterator = None


def end_workers(iterator) -> None:
    """End a DataLoader iterator's worker processes now (none in the main process's iterator).
    torch has no public call for it; `_shutdown_workers` is what its finaliser and the end of a pass call (checked by
    tests/unit/test_dependency_apis.py)."""
    shutdown = getattr(iterator, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()


@dataclass
class StreamPosition:
    """Where a rank's training stream stands: `drawn` batches drawn so far (the seed of the next pass) and `pass_start`,
    `drawn` when the current pass began. The datamodule's checkpoint state; its TrainLoader advances it."""

    drawn: int = 0
    pass_start: int = 0


class TrainLoader:
    """A fixed number of batches per pass from a MixedTrainStream, through one DataLoader (its workers persist
    across passes when `loader_kwargs` ask for it), advancing `position` (StreamPosition) by each batch drawn. A pass
    left after `drawn - pass_start` batches (fewer than `batches`) is finished first, from its own seed, with that many
    fewer batches (Lightning resumes the epoch at that batch). Iterable with a length, as Lightning wants."""

    def __init__(self, dataset: MixedTrainStream, batches: int, position: StreamPosition | None = None,
                 **loader_kwargs):
        self.dataset, self.batches, self.loader_kwargs = dataset, batches, loader_kwargs
        self.position = position or StreamPosition()
        self.loader: DataLoader | None = None

    def __len__(self) -> int:
        return self.batches

    def __iter__(self):
        if self.loader is None:
            self.loader = WorkerLoader(self.dataset, **self.loader_kwargs)
        position = self.position
        done = position.drawn - position.pass_start
        if not 0 < done < self.batches:  # the last pass ended (or none began): a new one
            position.pass_start, done = position.drawn, 0
        # set before the pass's iterator starts (or resumes) the workers: each reads them in MixedTrainStream.__iter__;
        # the batches a worker had prepared beyond the last pass are dropped, as non-persistent workers drop them
        self.dataset.pass_position = position.pass_start, done
        for batch in itertools.islice(self.loader, self.batches - done):
            position.drawn += 1
            yield batch

    def close(self) -> None:
        """End the workers now (a later pass starts new ones)."""
        if self.loader is not None:
            self.loader.close()
        self.loader = None


class OrderedSamples(IterableDataset):
    """Every sample of the ordered shard list ((source id, config, url) each) exactly once over (rank,
    world_size, DataLoader worker), in batches of `batch_size` (the last of each worker may be smaller)."""

    def __init__(self, shards: list[tuple[int, SourceConfig, str]], transform: SampleTransform, batch_size: int,
                 rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.shards, self.transform, self.batch_size = shards, transform, batch_size
        self.rank, self.world_size = rank, world_size

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker, workers = loader_worker()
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
                    batch.add(decode(raw, url, decode_images=self.transform.decodes_images), cfg, source_id, rng)
                    if len(batch) == self.batch_size:
                        yield batch.build()
                        batch = self.transform.batch(self.batch_size)
        if len(batch):
            yield batch.build()
