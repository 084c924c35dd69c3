"""Running a dataset recipe into shards.

Writing is atomic per shard (`.tar.tmp` renamed when complete) and resumable per chunk: a recipe splits
its work into chunks, each chunk writes `<split>-<chunk>-NNNNNN.tar` and, once all its shards are
complete, a marker `.done/<chunk>.json`. A rerun keeps finished chunks and redoes the rest.
`index.json` (samples per shard) and `summary.json` (written per split, skipped per reason, counted
repairs per name and reason) sit beside the shards. Recipe workers end when the recipe process dies
(Linux), so a killed run leaves no writer behind and a rerun only finds finished chunks and partial files
it redoes. See docs/datasets.md.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from tqdm import tqdm

from ..errors import InputError
from ..processes import end_with_parent
from .sample import Sample, encode
from .shards import INDEX_FILE
from .tar import TarWriter

SUMMARY_FILE = "summary.json"


DONE_DIR = ".done"


class ShardWriter:
    """Writes samples into `<directory>/<prefix>-NNNNNN.tar`, a new shard every max_count samples or
    max_size bytes. Each shard appears under its final name only once complete (TarWriter). A key written
    twice is an InputError naming both samples' origins (two samples of one key would merge on reading)."""

    def __init__(self, directory: str | os.PathLike, prefix: str, max_count: int = 1000, max_size: float = 256e6):
        self.directory, self.prefix = Path(directory), prefix
        self.max_count, self.max_size = max_count, max_size
        self.directory.mkdir(parents=True, exist_ok=True)
        self.counts: dict[str, int] = {}
        self.origins: dict[str, str] = {}  # key -> origin of the sample written under it
        self._tar: TarWriter | None = None
        self._count = self._size = 0

    def _finish(self):
        if self._tar is None:
            return
        self._tar.close()
        self.counts[self._tar.path.name] = self._count
        self._tar = None

    def write(self, sample: Sample) -> None:
        origin = sample.origin or f"sample {len(self.origins) + 1} of {self.directory / self.prefix}-*.tar"
        if sample.key in self.origins:
            raise InputError(f"sample key {sample.key!r} twice in one run: from {self.origins[sample.key]} "
                             f"and from {origin}")
        members = encode(sample)
        self.origins[sample.key] = origin
        nbytes = sum(len(v) for k, v in members.items() if k != "__key__")
        if self._tar is not None and (self._count >= self.max_count or self._size + nbytes > self.max_size):
            self._finish()
        if self._tar is None:
            self._tar = TarWriter(self.directory / f"{self.prefix}-{len(self.counts):06d}.tar")
            self._count = self._size = 0
        self._tar.add(sample.key, members)
        self._count += 1
        self._size += nbytes

    def close(self) -> dict[str, int]:
        """Finish the open shard; returns {shard name: samples}."""
        self._finish()
        return dict(self.counts)

    def abort(self) -> None:
        if self._tar is not None:
            self._tar.abort()
            self._tar = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        self.abort() if exc_type else self.close()


# -- recipes: chunked, parallel, resumable ---------------------------------------------------------
@dataclass(frozen=True)
class Skip:
    """Yielded by a recipe instead of a Sample for input it skips; counted by reason."""

    reason: str
    detail: str = ""


@dataclass(frozen=True)
class Count:
    """Yielded by a recipe beside a Sample it writes, for a repair made to it (e.g. a joint it unlabelled);
    summary.json's `counted` holds {name: {reason: n}}."""

    name: str
    reason: str


@dataclass(frozen=True)
class Chunk:
    """A unit of recipe work: all its samples go to one split. `name` has no '-' or '.'."""

    split: str
    name: str
    payload: Any = None


@dataclass
class RecipeSummary:
    """A recipe run's totals (to_dict: summary.json): samples written per split, skipped per reason (with examples),
    counted repairs per name and reason, samples per shard, chunks kept from an earlier run, the recipe's info."""

    written: Counter = field(default_factory=Counter)  # split -> samples
    skipped: Counter = field(default_factory=Counter)  # reason -> samples
    skipped_examples: list = field(default_factory=list)
    counted: dict = field(default_factory=dict)  # Count name -> Counter(reason -> n)
    shards: dict = field(default_factory=dict)  # shard name -> samples
    resumed_chunks: int = 0
    info: dict = field(default_factory=dict)  # recipe-specific facts for summary.json (e.g. motion clips)

    def to_dict(self) -> dict[str, Any]:
        return {**self.info, "written": dict(self.written), "skipped": dict(self.skipped),
                "counted": {name: dict(c) for name, c in sorted(self.counted.items())},
                "samples": sum(self.written.values()),
                "shards": len(self.shards), "resumed_chunks": self.resumed_chunks,
                "skipped_examples": self.skipped_examples[:50]}


def _read_marker(marker: Path) -> dict[str, Any] | None:
    """A finished chunk's record, None when there is none or it is unreadable (damaged by hand or by the disk):
    the chunk is then redone, as if it had never finished."""
    try:
        done = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):  # missing, or cut short
        return None
    keys = {"split", "shards", "skipped", "counted", "skipped_examples"}
    return done if isinstance(done, dict) and keys <= set(done) and isinstance(done["shards"], dict) else None


def _run_chunk(args) -> dict[str, Any]:
    out_dir, chunk, produce, max_count, max_size = args
    out_dir = Path(out_dir)
    marker = out_dir / DONE_DIR / f"{chunk.name}.json"
    done = _read_marker(marker)
    if done is not None:
        return {**done, "resumed": True}
    prefix = f"{chunk.split}-{chunk.name}"
    for stale in out_dir.glob(f"{prefix}-*.tar*"):
        stale.unlink()
    skipped: Counter = Counter()
    counted: dict[str, Counter] = {}
    examples = []
    with ShardWriter(out_dir, prefix, max_count, max_size) as writer:
        for item in produce(chunk):
            if isinstance(item, Skip):
                skipped[item.reason] += 1
                if len(examples) < 50:
                    examples.append(f"{item.reason}: {item.detail}")
            elif isinstance(item, Count):
                counted.setdefault(item.name, Counter())[item.reason] += 1
            else:
                writer.write(item)
    result = {"split": chunk.split, "shards": writer.counts, "skipped": dict(skipped), "counted": counted,
              "skipped_examples": examples}
    marker.parent.mkdir(exist_ok=True)
    write_json(marker, result)
    return {**result, "resumed": False}


def run_recipe(out_dir: str | os.PathLike, chunks: Sequence[Chunk],
               produce: Callable[[Chunk], Iterable[Sample | Skip | Count]],
               workers: int = 1, max_count: int = 1000, max_size: float = 256e6, desc: str = "recipe",
               info: dict | None = None) -> RecipeSummary:
    """Run `produce` over the chunks (in `workers` processes), write shards, index.json and summary.json
    (with `info`'s keys added).

    `produce` must be picklable (a module-level function or a functools.partial of one). Workers end with
    this process; an error here ends them at once, and a worker that died is a ChildProcessError.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = Counter(c.name for c in chunks)
    twice = [n for n, k in names.items() if k > 1]
    if twice:  # two inputs would write (and resume) the same shards
        raise InputError(f"{out_dir}: two inputs map to the chunk name {twice[0]!r} (a name keeps only letters, digits "
                         "and '_': 'a_b/c' and 'a/b_c', 'Lab Scene' and 'Lab_Scene' meet); rename one of them")
    if any("-" in n or "." in n for n in names):
        raise ValueError("chunk names contain no '-' or '.'")
    summary = RecipeSummary(info=dict(info or {}))
    jobs = [(str(out_dir), c, produce, max_count, max_size) for c in chunks]
    bar = tqdm(total=len(jobs), desc=desc, unit="chunk")
    pool = ProcessPoolExecutor(workers, multiprocessing.get_context("fork"), end_with_parent,
                               (os.getpid(),)) if workers > 1 else None
    try:
        results = (f.result() for f in as_completed([pool.submit(_run_chunk, job) for job in jobs])) if pool \
            else map(_run_chunk, jobs)
        for result in results:
            n = sum(result["shards"].values())
            summary.written[result["split"]] += n
            summary.skipped.update(result["skipped"])
            summary.skipped_examples.extend(result["skipped_examples"])
            for name, reasons in result.get("counted", {}).items():
                summary.counted.setdefault(name, Counter()).update(reasons)
            summary.shards.update(result["shards"])
            summary.resumed_chunks += result["resumed"]
            bar.update(1)
            bar.set_postfix(samples=sum(summary.written.values()), skipped=sum(summary.skipped.values()))
    except BaseException as e:
        if pool:
            pool.shutdown(wait=False, cancel_futures=True)
            for worker in multiprocessing.active_children():
                worker.kill()
        if isinstance(e, BrokenProcessPool):
            raise ChildProcessError(f"{out_dir}: a recipe worker died (killed, or out of memory); rerun the same "
                                    "command to resume") from None
        raise
    finally:
        bar.close()
        if pool:
            pool.shutdown()
    for split in {c.split for c in chunks}:
        summary.written.setdefault(split, 0)
    write_index(out_dir, summary)
    return summary


def write_json(path: str | os.PathLike, data: Any, indent: int | None = None) -> None:
    """`data` as JSON into `path`, replaced atomically (a per-process temporary file, so ranks or workers
    writing the same file at once never leave a partial one)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=indent))
    os.replace(tmp, path)


def write_index(out_dir: str | os.PathLike, summary: RecipeSummary) -> None:
    """OUT/index.json (samples per shard) and OUT/summary.json (summary.to_dict()), each replaced atomically."""
    write_json(Path(out_dir) / INDEX_FILE, {"shards": dict(sorted(summary.shards.items()))}, indent=1)
    write_json(Path(out_dir) / SUMMARY_FILE, summary.to_dict(), indent=1)


def print_summary(summary: RecipeSummary, out_dir) -> None:
    """Print a run's totals: samples and shards written to out_dir, chunks kept, then per split, per skip reason and
    per counted repair."""
    d = summary.to_dict()
    print(f"wrote {d['samples']} samples in {d['shards']} shards to {out_dir} "
          f"({d['resumed_chunks']} chunks kept from an earlier run)")
    for split, n in sorted(d["written"].items()):
        print(f"  {split:>6}: {n}")
    for reason, n in sorted(d["skipped"].items()):
        print(f"  skipped {n}: {reason}")
    for name, reasons in d["counted"].items():
        for reason, n in sorted(reasons.items()):
            print(f"  {name} {n}: {reason}")
