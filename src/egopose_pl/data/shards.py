"""Writing, indexing and checking shards.

Writing is atomic per shard (`.tar.tmp` renamed when complete) and resumable per chunk: a recipe splits
its work into chunks, each chunk writes `<split>-<chunk>-NNNNNN.tar` and, once all its shards are
complete, a marker `.done/<chunk>.json`. A rerun keeps finished chunks and redoes the rest.
`index.json` (samples per shard) and `summary.json` (written per split, skipped per reason, counted
repairs per name and reason) sit beside the shards. Recipe workers end when the recipe process dies
(Linux), so a killed run leaves no writer behind and a rerun only finds finished chunks and partial files
it redoes.
"""

from __future__ import annotations

import ctypes
import glob
import io
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import tarfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator, Mapping, Sequence
from urllib.parse import urlparse

import braceexpand
from tqdm import tqdm

from ..actions import category_name
from ..errors import InputError
from .sample import Sample, SampleError, decode, encode

INDEX_FILE = "index.json"
SUMMARY_FILE = "summary.json"
DONE_DIR = ".done"


class TarWriter:
    """One tar written as `<path>.tmp` and renamed to `path` by `close` (`abort` deletes it), so a file under
    its final name is complete. Members get mode 0o644 and mtime 0: the same samples give the same bytes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self._tar = tarfile.open(self.tmp, "w")

    def add(self, key: str, members: Mapping[str, bytes]) -> int:
        """Write `<key>.<ext>` for each ext -> bytes (keys starting with '__' skipped); returns the bytes added."""
        nbytes = 0
        for ext, data in members.items():
            if ext.startswith("__"):
                continue
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size, info.mode, info.mtime = len(data), 0o644, 0
            self._tar.addfile(info, io.BytesIO(data))
            nbytes += len(data)
        return nbytes

    def close(self) -> None:
        self._tar.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self._tar.close()
        self.tmp.unlink(missing_ok=True)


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


def _run_chunk(args) -> dict[str, Any]:
    out_dir, chunk, produce, max_count, max_size = args
    out_dir = Path(out_dir)
    marker = out_dir / DONE_DIR / f"{chunk.name}.json"
    if marker.exists():
        return {**json.loads(marker.read_text()), "resumed": True}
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


def _end_with_parent(parent: int) -> None:
    """Recipe worker initializer: the kernel kills the worker when the recipe process dies (Linux
    prctl(PR_SET_PDEATHSIG)); a worker whose parent is already gone exits at once."""
    libc = ctypes.CDLL(None)
    if hasattr(libc, "prctl"):
        libc.prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os._exit(1)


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
    names = [c.name for c in chunks]
    if len(set(names)) != len(names) or any("-" in n or "." in n for n in names):
        raise ValueError("chunk names must be unique and contain no '-' or '.'")
    summary = RecipeSummary(info=dict(info or {}))
    jobs = [(str(out_dir), c, produce, max_count, max_size) for c in chunks]
    bar = tqdm(total=len(jobs), desc=desc, unit="chunk")
    pool = ProcessPoolExecutor(workers, multiprocessing.get_context("fork"), _end_with_parent,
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


# -- reading and checking --------------------------------------------------------------------------
# Shards are local paths or URLs. A URL (any scheme but a one-letter one) is read through webdataset's gopen
# scheme table: `pipe:CMD` (the command's standard output, e.g. `pipe:aws s3 cp s3://b/x/train-000000.tar -`),
# http(s):// (curl), gs://, sftp://, ... Local paths, directories and globs expand on the disk; a URL list
# expands by brace pattern only (nothing can list a remote folder).
def is_url(shard: str) -> bool:
    """Whether a shard name is a URL (read through webdataset's gopen) rather than a local path."""
    return len(urlparse(shard).scheme) > 1


def expand_paths(paths: Iterable[str], suffix: str = ".tar") -> list[str]:
    """Files, directories (all *.tar below, sorted), brace patterns ({000..009}), globs and '::' joins;
    URLs by brace pattern only. FileNotFoundError naming a local path or glob that matches nothing, or a URL
    of a scheme nothing reads."""
    out: list[str] = []
    for path in paths:
        for part in str(path).split("::"):
            for p in braceexpand.braceexpand(part):
                if is_url(p):
                    from webdataset.gopen import gopen_schemes

                    scheme = urlparse(p).scheme
                    if scheme not in gopen_schemes and scheme != "file":
                        raise FileNotFoundError(f"shard URL {p!r}: no reader for the scheme '{scheme}:' (known: "
                                                f"{', '.join(s for s in gopen_schemes if s != '__default__')}, file)")
                    out.append(p)
                elif os.path.isdir(p):
                    out.extend(sorted(str(f) for f in Path(p).rglob(f"*{suffix}")))
                elif any(c in p for c in "*?["):
                    matches = sorted(glob.glob(p))
                    if not matches:
                        raise FileNotFoundError(f"no shards match {p!r}")
                    out.extend(matches)
                else:
                    if not os.path.exists(p):
                        raise FileNotFoundError(f"shard not found: {p}")
                    out.append(p)
    return out


_TAR_NAME = re.compile(r"[^/\s'\"]+\.tar(?![\w.])")  # a shard's file name inside a URL or a pipe: command


def shard_name(shard: str) -> str:
    """The shard's file name: of a local path, or the last `*.tar` path component of a URL."""
    if not is_url(shard):
        return Path(shard).name
    names = _TAR_NAME.findall(shard)
    return names[-1] if names else shard


def index_location(shard: str) -> str | None:
    """Where the index.json beside a shard would be: its folder's for a local path; for a URL the same URL
    with the shard's file name replaced (`pipe:aws s3 cp s3://b/x/index.json -`); None when a URL names no
    `*.tar`."""
    if not is_url(shard):
        return str(Path(shard).parent / INDEX_FILE)
    found = list(_TAR_NAME.finditer(shard))
    return None if not found else shard[:found[-1].start()] + INDEX_FILE + shard[found[-1].end():]


_STREAM_PIECE = 1 << 24  # bytes read at a time from a stream of unknown length
_MAX_INDEX_BYTES = 1 << 26


def open_shard(shard: str) -> BinaryIO:
    """A binary stream of a shard: a local file opened directly, a URL through webdataset's gopen (a
    `webdataset.gopen.Pipe` for pipe: and curl URLs). Raises OSError / ValueError when it cannot open."""
    if not is_url(shard):
        return open(shard, "rb")
    from webdataset.gopen import gopen

    return gopen(shard, "rb", bufsize=1 << 20)


def _pipe(stream):
    """`stream` when it is a webdataset Pipe (a pipe: or curl URL's command), else None."""
    gopen = sys.modules.get("webdataset.gopen")  # not imported: no stream can be one
    return stream if gopen is not None and isinstance(stream, gopen.Pipe) else None


def _command_failure(stream, wait: float) -> str | None:
    """For a webdataset Pipe whose command ended with an error within `wait` seconds: 'CMD exited with
    status N'; else None (not a command, it succeeded, or it still runs)."""
    if _pipe(stream) is None:
        return None
    try:
        status = stream.proc.wait(wait)
    except subprocess.TimeoutExpired:
        return None
    if status in stream.ignore_status:
        return None
    args = stream.args[0][0]
    return f"{args if isinstance(args, str) else args[0]} exited with status {status}"


def _finish(stream) -> None:
    """Close a stream read to its end of archive; a command's output is drained first, so that its exit
    status is checked (OSError naming the command when it failed)."""
    try:
        while _pipe(stream) is not None and stream.read(1 << 16):
            pass
        stream.close()
    except OSError as e:
        raise OSError(_command_failure(stream, 30) or str(e)) from None


def _abandon(stream) -> None:
    """Close a stream not read to its end (a reader that stopped early, an error): a command still
    writing is killed instead of waited for, and its exit status not checked."""
    if _pipe(stream) is not None:
        stream.ignore_errors = True
        if stream.proc.poll() is None:
            stream.proc.kill()
    try:
        stream.close()
    except OSError:
        pass


def _known_size(stream) -> int | None:
    """Bytes of a regular file, None for a pipe or a network stream."""
    try:
        return os.fstat(stream.fileno()).st_size if stream.seekable() else None
    except (AttributeError, OSError, ValueError):
        return None


_ZERO_BLOCK = bytes(512)
_REGULAR_TYPES = (b"0", b"\0", b"7")


def _tar_number(field: bytes) -> int:
    """A tar header number: octal text, or GNU base-256 (first byte 0x80 / 0xff)."""
    if field[0] in (0o200, 0o377):
        value = int.from_bytes(field[1:], "big")
        return value - (1 << (8 * len(field) - 8)) if field[0] == 0o377 else value
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text or b"0", 8)
    except ValueError:
        raise tarfile.ReadError(f"invalid header number {field!r}") from None


def _pax_records(data: bytes) -> dict[str, str]:
    """pax extended header records ("<len> <key>=<value>\n", len counting the whole record) -> {key: value};
    tarfile.ReadError for a record whose length does not frame it (zero, past the header's data, not ending in a
    newline: a loop or a misread otherwise) or a non-numeric size."""
    out, pos = {}, 0
    while pos < len(data) and data[pos:pos + 1] != b"\0":
        space = data.find(b" ", pos, pos + 21)
        digits = data[pos:space] if space > pos else b""
        length = int(digits) if digits.isdigit() else 0
        end = pos + length
        if length <= len(digits) + 1 or end > len(data) or data[end - 1:end] != b"\n":
            raise tarfile.ReadError(f"bad pax header record at byte {pos} of {len(data)}")
        key, _, value = data[space + 1:end - 1].partition(b"=")
        out[key.decode("utf-8", "surrogateescape")] = value.decode("utf-8", "surrogateescape")
        pos = end
    if "size" in out and not out["size"].isdigit():
        raise tarfile.ReadError(f"bad pax size {out['size']!r}")
    return out


_TAIL_LIMIT = 1 << 20  # bytes after the end-of-archive block read to check them (records pad to 10240)


def _check_tail(f) -> None:
    """After the end-of-archive block only zero padding may follow: tarfile.ReadError naming what does (a second
    archive concatenated into one stream, a writer that keeps writing), read at most _TAIL_LIMIT bytes."""
    tail = f.read(_TAIL_LIMIT + 1)
    if len(tail) > _TAIL_LIMIT:
        raise tarfile.ReadError(f"data after end of archive: more than {_TAIL_LIMIT} bytes follow it")
    if tail.strip(b"\0"):
        raise tarfile.ReadError(f"data after end of archive: {len(tail)} bytes, not zero padding (concatenated "
                                "archives are read as one shard each, not one stream)")


def _tar_files(f, file_size: int | None = None) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of each regular file of an uncompressed tar stream, in order, with far fewer calls
    than tarfile: ustar / GNU / pax headers (long names from GNU 'L' or pax 'path', pax 'size'), header
    checksums checked, other member types skipped. A short read, a bad checksum or a missing
    end-of-archive block raises tarfile.ReadError (tarfile's stream mode stops silently on some).
    `file_size`: the bytes of a regular file (a member declaring more than follow is refused before any
    read); None for a stream (pipe, network), read in pieces of at most _STREAM_PIECE bytes so that a
    header declaring more than arrives allocates at most that much beyond what arrived."""
    long_name, pax = None, {}
    while True:
        header = f.read(512)
        if header == _ZERO_BLOCK:
            return
        if len(header) < 512:
            raise tarfile.ReadError("unexpected end of data" if header or long_name or pax
                                    else "unexpected end of data (no end-of-archive block)")
        if _tar_number(header[148:156]) != sum(header[:148]) + 256 + sum(header[156:]):
            raise tarfile.ReadError("bad checksum in a header")
        kind = header[156:157]
        size = int(pax["size"]) if "size" in pax else _tar_number(header[124:136])
        padding = -size % 512
        if file_size is not None:
            if not 0 <= size <= file_size - f.tell():  # checked before reading: nothing beyond the file is allocated
                raise tarfile.ReadError(f"a member header declares {size} bytes, the file holds "
                                        f"{file_size - f.tell()} more")
            data = f.read(size)
            if padding:
                f.seek(padding, 1)
        elif size < 0:
            raise tarfile.ReadError(f"a member header declares {size} bytes")
        else:
            data = f.read(size) if size <= _STREAM_PIECE else _read_pieces(f, size)
            if len(data) == size and padding and len(f.read(padding)) < padding:
                raise tarfile.ReadError("unexpected end of data")
        if len(data) < size:
            raise tarfile.ReadError("unexpected end of data")
        if kind == b"L":
            long_name = data.rstrip(b"\0").decode("utf-8", "surrogateescape")
        elif kind == b"x":
            pax = _pax_records(data)
        elif kind == b"g":
            pass
        else:
            name = pax.get("path") or long_name or header[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            long_name, pax = None, {}
            if kind in _REGULAR_TYPES and not name.endswith("/"):
                yield name, data


def _read_pieces(f, size: int) -> bytes:
    """Up to `size` bytes of a stream, read _STREAM_PIECE at a time (fewer when it ends)."""
    pieces, left = [], size
    while left:
        piece = f.read(min(left, _STREAM_PIECE))
        if not piece:
            break
        pieces.append(piece)
        left -= len(piece)
    return b"".join(pieces)


def iter_raw_samples(shard: str) -> Iterator[dict[str, Any]]:
    """Raw samples (member bytes grouped by key) of one tar (a path or URL, `open_shard`), in order. A damaged
    tar, a stream that ends early or a command that fails raises SampleError naming the shard and the last
    key read. A reader that stops early kills a command still writing."""
    current: dict[str, Any] = {}
    stream = None
    try:
        stream = open_shard(shard)
        reader = getattr(stream, "stream", stream)  # a Pipe's own pipe: its status is checked once, at the end
        for member, data in _tar_files(reader, _known_size(reader)):
            key, _, ext = os.path.basename(member).partition(".")
            if current and current["__key__"] != key:
                yield current
                current = {}
            if not current:
                current = {"__key__": key, "__url__": shard}
            current[ext] = data
        _check_tail(reader)
        stream, finished = None, stream
        _finish(finished)
    except (tarfile.TarError, EOFError, OSError, ValueError) as e:
        failure = None if stream is None else _command_failure(stream, 2)  # a stream that ended: its command too
        reason = failure if failure and isinstance(e, OSError) else f"{e} ({failure})" if failure else str(e)
        raise SampleError(shard, current.get("__key__", "<start>"), f"damaged tar: {reason}") from None
    finally:
        if stream is not None:
            _abandon(stream)
    if current:
        yield current


@dataclass
class CheckReport:
    samples: int = 0
    by_source: Counter = field(default_factory=Counter)
    by_split: Counter = field(default_factory=Counter)
    by_category: Counter = field(default_factory=Counter)
    errors: list = field(default_factory=list)  # {"shard", "key", "reason"}

    def to_dict(self) -> dict[str, Any]:
        return {"samples": self.samples, "by_source": dict(self.by_source), "by_split": dict(self.by_split),
                "by_category": dict(self.by_category), "errors": self.errors}


def check_shards(paths: Sequence[str], progress: bool = True) -> CheckReport:
    """Decode and validate every sample; count good samples per source / split / action category,
    and list bad ones. Also flags shards whose sample count disagrees with their index.json, and malformed
    index.json files. FileNotFoundError when the paths hold no shard."""
    report = CheckReport()
    shards = expand_paths(paths)
    if not shards:
        raise FileNotFoundError(f"no shards in {' '.join(map(str, paths))}")
    indexes: dict[str | None, dict[str, int]] = {None: {}}
    for location in dict.fromkeys(index_location(s) for s in shards):
        index = {} if location is None else read_index(location)
        if isinstance(index, str):
            report.errors.append({"shard": location, "key": "<index>", "reason": index})
        indexes[location] = {} if isinstance(index, str) else index
    for shard in tqdm(shards, desc="check", unit="shard", disable=not progress):
        seen = 0
        try:
            for raw in iter_raw_samples(shard):
                seen += 1
                try:
                    sample = decode(raw, shard)
                except SampleError as e:
                    report.errors.append({"shard": e.shard, "key": e.key, "reason": e.reason})
                    continue
                report.samples += 1
                report.by_source[sample.meta["source"]] += 1
                report.by_split[sample.meta["split"]] += 1
                report.by_category[category_name(sample.meta.get("action_category")) or "none"] += 1
        except SampleError as e:
            report.errors.append({"shard": e.shard, "key": e.key, "reason": e.reason})
        expected = indexes[index_location(shard)].get(shard_name(shard))
        if expected is not None and expected != seen:
            report.errors.append({"shard": shard, "key": "<index>",
                                  "reason": f"index.json says {expected} samples, found {seen}"})
    return report


def read_index(location: str | os.PathLike) -> dict[str, int] | str:
    """{shard name: samples} of the index.json at `location` (a path or URL, `index_location`; {} when there is
    none or it cannot be reached), or why it is malformed."""
    try:
        text = _fetch(str(location))
        if text is None:
            return {}
        shards = json.loads(text).get("shards", {})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as e:
        return f"not a readable index.json: {e}"
    if not isinstance(shards, dict) or not all(isinstance(n, int) and not isinstance(n, bool) for n in shards.values()):
        return "not an index.json: 'shards' must map shard names to sample counts"
    return shards


def _fetch(location: str) -> bytes | None:
    """The bytes of a small file at a path or URL (at most _MAX_INDEX_BYTES), None when it is not there: a
    missing file, a command that fails (its stderr kept quiet) or a URL that does not answer."""
    if not is_url(location):  # an unreadable local file is an OSError
        return Path(location).read_bytes() if os.path.exists(location) else None
    if location.startswith("pipe:"):
        done = subprocess.run(location[5:], shell=True, capture_output=True)
        return done.stdout[:_MAX_INDEX_BYTES] if done.returncode == 0 and done.stdout else None
    stream = None
    try:
        stream = open_shard(location)
        data = stream.read(_MAX_INDEX_BYTES)
        stream, finished = None, stream
        _finish(finished)
        return data or None
    except (OSError, ValueError):
        return None
    finally:
        if stream is not None:
            _abandon(stream)


def indexed_counts(shards: Sequence[str]) -> dict[str, int | None]:
    """Samples of each shard as the index.json beside it lists them (None where it has none or none can be
    reached: count them in one pass); InputError naming a malformed index.json."""
    indexes: dict[str | None, dict[str, int] | str] = {None: {}}
    for location in dict.fromkeys(index_location(s) for s in shards):
        indexes[location] = {} if location is None else read_index(location)
        if isinstance(indexes[location], str):
            raise InputError(f"{location}: {indexes[location]}")
    return {shard: indexes[index_location(shard)].get(shard_name(shard)) for shard in shards}


def first_raw_sample(urls: Sequence[str]) -> dict[str, Any] | None:
    """The first raw sample of the first shard holding one, None when none does; each shard is read only up to
    its first sample (a damaged one holds none)."""
    for url in urls:
        samples = iter_raw_samples(url)
        try:
            raw = next(samples, None)
            if raw is not None:
                return raw
        except SampleError:
            continue
        finally:
            samples.close()
    return None


def holds_samples(urls: Sequence[str]) -> bool:
    """Whether any of the shards holds a sample (first_raw_sample)."""
    return first_raw_sample(urls) is not None
