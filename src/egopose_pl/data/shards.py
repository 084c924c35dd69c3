"""Opening shards: paths, globs and brace patterns, `pipe:` commands and http(s) URLs (with bounded index reads),
their `index.json` sample counts, and raw samples (key -> {extension: bytes}) read through data/tar.py.
See docs/data-format.md.
"""

from __future__ import annotations

import glob
import json
import os
import re
import select
import shlex
import signal
import subprocess
import tarfile
import time
from functools import partial
from pathlib import Path
from typing import Any, BinaryIO, Iterable, Iterator, Sequence
from urllib.parse import urlparse

import braceexpand

from ..errors import InputError
from ..processes import end_with_parent
from .sample import SampleError
from .tar import check_tail, tar_files

INDEX_FILE = "index.json"


# -- reading and checking --------------------------------------------------------------------------
# Shards are local paths or URLs. A URL (any scheme but a one-letter one) is read by scheme: `pipe:CMD` (the
# command's standard output, e.g. `pipe:aws s3 cp s3://b/x/train-000000.tar -`) and http(s):// (curl) as a
# ShardCommand; webdataset gopen's other schemes (gs:// through gsutil, sftp://, ...) through gopen; every other
# protocol fsspec knows (s3://, az://, gcs://, hf://, memory://, ...) through fsspec, with its backend package
# installed (s3fs for s3://). Local paths, directories and globs expand on the disk; a URL list expands by brace
# pattern, and an fsspec URL by glob too (fsspec lists the remote folder); other URLs cannot be listed.
OWN_SCHEMES = ("pipe", "http", "https")


def is_url(shard: str) -> bool:
    """Whether a shard name is a URL rather than a local path."""
    return len(urlparse(shard).scheme) > 1


def _fsspec_protocol(url: str) -> bool:
    """Whether a URL is read through fsspec: a protocol fsspec knows that neither this module nor gopen reads."""
    from fsspec.registry import known_implementations
    from webdataset.gopen import gopen_schemes

    scheme = urlparse(url).scheme
    return scheme not in OWN_SCHEMES and scheme not in gopen_schemes and scheme in known_implementations


def _expand_url(url: str) -> list[str]:
    """A URL as itself, or the sorted matches of an fsspec URL holding a glob; FileNotFoundError for a scheme
    nothing reads, an fsspec backend that is not installed, or a glob that matches nothing."""
    from webdataset.gopen import gopen_schemes

    scheme = urlparse(url).scheme
    if _fsspec_protocol(url):
        if not any(c in url for c in "*?["):
            return [url]
        import fsspec

        try:
            fs, path = fsspec.core.url_to_fs(url)
            matches = sorted(fs.unstrip_protocol(m) for m in fs.glob(path))
        except ImportError as e:
            raise FileNotFoundError(f"shard URL {url!r}: {e}") from None
        if not matches:
            raise FileNotFoundError(f"no shards match {url!r}")
        return matches
    if scheme not in gopen_schemes and scheme not in OWN_SCHEMES and scheme != "file":
        gopen_only = ", ".join(s for s in gopen_schemes if s not in OWN_SCHEMES and s != "__default__")
        raise FileNotFoundError(f"shard URL {url!r}: no reader for the scheme '{scheme}:' (known: pipe, http, "
                                f"https, file, webdataset's {gopen_only} and fsspec's protocols: s3, az, gcs, ...)")
    return [url]


def expand_paths(paths: Iterable[str], suffix: str = ".tar") -> list[str]:
    """Files, directories (all *.tar below, sorted), brace patterns ({000..009}), globs and '::' joins;
    URLs by brace pattern (fsspec URLs by glob too). FileNotFoundError naming a local path or glob that matches
    nothing, a pattern with unbalanced braces, or a URL of a scheme nothing reads."""
    out: list[str] = []
    for path in paths:
        for part in str(path).split("::"):
            try:
                expanded = list(braceexpand.braceexpand(part))
            except braceexpand.UnbalancedBracesError:
                raise FileNotFoundError(f"shard pattern {part!r}: unbalanced braces (it matches no file)") from None
            for p in expanded:
                if is_url(p):
                    out.extend(_expand_url(p))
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


_SHELL_OPERATORS = re.compile(r"[|;&<>`$]")  # a pipe: command holding one is never rewritten (and run) for an index


def index_location(shard: str) -> str | None:
    """Where the index.json beside a shard would be: its folder's for a local path; for a URL the same URL
    with the shard's file name replaced (`pipe:aws s3 cp s3://b/x/index.json -`). None (no index: the samples
    are counted in one pass) where that is not a plain substitution: a URL naming no `*.tar` or more than one, a
    `pipe:` command with a shell operator (`cat SRC/x.tar | tee CACHE/x.tar` would write over CACHE/index.json)."""
    if not is_url(shard):
        return str(Path(shard).parent / INDEX_FILE)
    found = list(_TAR_NAME.finditer(shard))
    if len(found) != 1 or (shard.startswith("pipe:") and _SHELL_OPERATORS.search(shard)):
        return None
    return shard[:found[0].start()] + INDEX_FILE + shard[found[0].end():]


_MAX_INDEX_BYTES = 1 << 26
INDEX_TIMEOUT = 30.0  # s: an index fetch that has not finished by then is given up (the samples are counted instead)


HTTP_RETRIES = 3  # curl's retries of a transient http error (503, 429, ...), 2 s apart; webdataset's own curl
# command retries 30 times, a minute of silence per URL

STREAM_TIMEOUT = 120.0  # s without a byte from a pipe: or http stream: the shard is damaged (a stalled source)

# The shell that runs a shard's command: the command in the background, in the shell's own process group; SIGTERM
# to the shell (sent by the kernel when the opener dies, `end_with_parent`) ends the whole group, so neither the
# shell nor a child of it (`curl`, `aws`, the parts of a `cat ... | tee ...`) outlives the process reading it.
_GROUP_GUARD = 'trap "trap - TERM; kill 0" TERM; eval "$1" & wait $!'


def _start_command_child(parent: int) -> None:
    """preexec_fn of a shard command: TERM when `parent` dies, and the signals a DataLoader worker ignores
    (SIGTERM, SIGUSR1: inherited through exec, and an ignored signal cannot be trapped) back to their default."""
    end_with_parent(parent, signal.SIGTERM)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGUSR1, signal.SIG_DFL)


class ShardCommand:
    """A shell command's standard output, the stream of a `pipe:CMD` or http(s) shard (curl). The command runs in
    its own process group, ended with it when the stream is abandoned (`kill`) and when the process that opened it
    dies, whatever ended that process. `fileno` / `read` / `close` as a binary stream; `failure` tells how the
    command ended. `pipe`: a command webdataset's gopen already started (gs:, sftp:, ais:, ...; a
    webdataset.gopen.Pipe), adopted as it is: read, timed, checked and killed the same way, but without a process
    group or a parent-death signal."""

    def __init__(self, command: str, quiet: bool = False, pipe=None):
        self.command, self.group = command, pipe is None
        if pipe is None:
            self.proc = subprocess.Popen(["sh", "-c", _GROUP_GUARD, "sh", command], stdout=subprocess.PIPE,
                                         stderr=subprocess.DEVNULL if quiet else None, start_new_session=True,
                                         preexec_fn=partial(_start_command_child, os.getpid()))
        else:  # kept: its finaliser closes the stream; its own status check left to ours
            self.pipe, pipe.ignore_errors, self.proc = pipe, True, pipe.proc
        self.stream = self.proc.stdout

    def fileno(self) -> int:
        return self.stream.fileno()

    def read(self, size: int = -1) -> bytes:
        return self.stream.read(size)

    def failure(self, wait: float) -> str | None:
        """'CMD exited with status N' when the command ended with an error within `wait` s, else None (it
        succeeded or still runs)."""
        try:
            status = self.proc.wait(wait)
        except subprocess.TimeoutExpired:
            return None
        return None if status == 0 else f"{self.command} exited with status {status}"

    def kill(self) -> None:
        """End the command's process group (it may still be writing) and close the stream."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL) if self.group else self.proc.kill()
            except ProcessLookupError:
                pass
        self.proc.wait()
        self.stream.close()

    def close(self) -> None:
        """Close the stream and wait for the command to end (at most STREAM_TIMEOUT s, then it is killed);
        OSError naming the command when it ended with an error or did not end."""
        self.stream.close()
        failure = self.failure(STREAM_TIMEOUT)
        if self.proc.poll() is None:
            self.kill()
            failure = f"{self.command} still ran {STREAM_TIMEOUT:g} s after its output ended"
        if failure:
            raise OSError(failure)


def open_shard(shard: str, quiet: bool = False) -> BinaryIO | ShardCommand:
    """A binary stream of a shard: a local file opened directly, a `pipe:` command or an http(s) URL as a
    ShardCommand (curl with HTTP_RETRIES retries; its error on stderr unless `quiet`), an fsspec protocol's URL
    through fsspec, any other through webdataset's gopen (its commands adopted as ShardCommands). Raises OSError /
    ValueError when it cannot open."""
    if not is_url(shard):
        return open(shard, "rb")
    if shard.startswith("pipe:"):
        return ShardCommand(shard[5:], quiet)
    if urlparse(shard).scheme in ("http", "https"):
        return ShardCommand(shlex.join(["curl", "--connect-timeout", "30", "--retry", str(HTTP_RETRIES),
                                        "--retry-delay", "2", "-f", "-s", "-S", "-L", shard]), quiet)
    if _fsspec_protocol(shard):
        import fsspec

        try:
            return fsspec.open(shard, "rb").open()
        except ImportError as e:  # the protocol's backend (s3fs, adlfs, gcsfs, ...) is not installed
            raise OSError(str(e)) from None
    from webdataset.gopen import Pipe, gopen

    stream = gopen(shard, "rb", bufsize=1 << 20)
    if isinstance(stream, Pipe):  # a command (gsutil, curl, ais, ...) of webdataset's, already running
        args = stream.args[0][0]
        return ShardCommand(args if isinstance(args, str) else shlex.join(args), pipe=stream)
    return stream


def _finish(stream) -> None:
    """Close a stream read to its end of archive; a command's output is drained first, so that its exit
    status is checked (OSError naming the command when it failed)."""
    if isinstance(stream, ShardCommand):
        while stream.read(1 << 16):
            pass
    stream.close()


def _abandon(stream) -> None:
    """Close a stream not read to its end (a reader that stopped early, an error): a command still
    writing is killed instead of waited for, and its exit status not checked."""
    if isinstance(stream, ShardCommand):
        stream.kill()
        return
    try:
        stream.close()
    except OSError:
        pass


class _TimedStream:
    """A command's output read straight from its file descriptor, each read waiting at most `timeout` s for the
    next bytes and, with `total`, the whole stream at most `total` s (TimeoutError then: a stalled pipe or server
    would otherwise hang every reader silently)."""

    def __init__(self, stream, timeout: float, total: float | None = None):
        self.fd, self.timeout = stream.fileno(), timeout
        self.deadline = None if total is None else time.monotonic() + total

    def read(self, size: int = -1) -> bytes:
        parts, left = [], size
        while left != 0:
            wait = self.timeout if self.deadline is None else min(self.timeout, self.deadline - time.monotonic())
            if wait <= 0 or not select.select([self.fd], [], [], wait)[0]:
                raise TimeoutError(f"no data for {self.timeout:g} s: a stalled stream" if wait == self.timeout
                                   else "not finished in time: a stalled stream")
            piece = os.read(self.fd, left if left > 0 else 1 << 20)
            if not piece:
                break
            parts.append(piece)
            left -= len(piece) if left > 0 else 0
        return b"".join(parts)


def _known_size(stream) -> int | None:
    """Bytes of a regular file, None for a pipe or a network stream."""
    try:
        return os.fstat(stream.fileno()).st_size if stream.seekable() else None
    except (AttributeError, OSError, ValueError):
        return None


def iter_raw_samples(shard: str) -> Iterator[dict[str, Any]]:
    """Raw samples (member bytes grouped by key) of one tar (a path or URL, `open_shard`), in order. A damaged
    tar, a stream that ends early or a command that fails raises SampleError naming the shard and the last
    key read. A reader that stops early kills a command still writing."""
    current: dict[str, Any] = {}
    stream = None
    try:
        stream = open_shard(shard)
        reader = _TimedStream(stream, STREAM_TIMEOUT) if isinstance(stream, ShardCommand) else stream
        for member, data in tar_files(reader, _known_size(reader)):
            key, _, ext = os.path.basename(member).partition(".")
            if current and current["__key__"] != key:
                yield current
                current = {}
            if not current:
                current = {"__key__": key, "__url__": shard}
            current[ext] = data
        check_tail(reader)
        stream, finished = None, stream
        _finish(finished)
    except (tarfile.TarError, EOFError, OSError, ValueError) as e:
        # a stream that ended: its command too, and how
        failure = stream.failure(2) if isinstance(stream, ShardCommand) else None
        reason = failure if failure and isinstance(e, OSError) else f"{e} ({failure})" if failure else str(e)
        raise SampleError(shard, current.get("__key__", "<start>"), f"damaged tar: {reason}") from None
    finally:
        if stream is not None:
            _abandon(stream)
    if current:
        yield current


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
    missing file, a command that fails (its stderr kept quiet), a URL that does not answer, stalls for
    INDEX_TIMEOUT s or sends more than the bound."""
    if not is_url(location):  # an unreadable local file is an OSError
        return Path(location).read_bytes() if os.path.exists(location) else None
    stream = None
    try:
        stream = open_shard(location, quiet=True)
        reader = _TimedStream(stream, INDEX_TIMEOUT, INDEX_TIMEOUT) if isinstance(stream, ShardCommand) else stream
        data = reader.read(_MAX_INDEX_BYTES + 1)
        if len(data) > _MAX_INDEX_BYTES:
            return None  # larger than any index: abandoned (killed), not drained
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
    """The first raw sample of the first shard holding one; each shard is read only up to its first sample. None
    when every shard is empty; when none holds a readable sample and one is damaged (a 404, a failing `pipe:`, a
    tar cut inside its first sample), the SampleError of the first damaged one."""
    damage = None
    for url in urls:
        samples = iter_raw_samples(url)
        try:
            raw = next(samples, None)
            if raw is not None:
                return raw
        except SampleError as e:
            damage = damage or e
        finally:
            samples.close()
    if damage is not None:
        raise damage
    return None
