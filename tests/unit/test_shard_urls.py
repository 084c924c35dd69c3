"""Shards read from webdataset URLs (`pipe:CMD`, http:// from a loopback server) equal the same shards read
from the disk, in training, validation and `egopose data check`; a URL that fails is named."""

from __future__ import annotations

import functools
import http.server
import io
import json
import re
import subprocess
import sys
import tarfile
import threading
import time

import fsspec
import pytest
import torch

from egopose_pl.cli.data import data_main
from egopose_pl.data.check import check_shards
from egopose_pl.data.datamodule import EgoPoseDataModule, SourceConfig
from egopose_pl.data.sample import SampleError
from egopose_pl.data.shards import expand_paths, index_location, indexed_counts, iter_raw_samples
from egopose_pl.errors import InputError

from helpers.processes import live_members

SMALL = dict(batch_size=3, num_workers=0, image_size=64, batches_per_epoch=4, shuffle_buffer=4)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture
def shards(make_fisheye_shards, tmp_path):
    """3 train and 2 val shards under tmp_path/{train,val}, an http server on 127.0.0.1 (a free port) serving
    tmp_path, stopped at the end. Yields {"root": tmp_path, "http": base URL}."""
    make_fisheye_shards("train", n_shards=3, per_shard=4, prefix="train")
    make_fisheye_shards("val", n_shards=2, per_shard=3, prefix="val", seed=1)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                             functools.partial(_QuietHandler, directory=str(tmp_path)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield {"root": tmp_path, "http": f"http://127.0.0.1:{server.server_address[1]}"}
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


MEMORY = "memory:///egopose-tests"  # fsspec's in-process file system: an fsspec protocol with no backend to install


@pytest.fixture(autouse=True)
def _empty_memory_fs():
    yield
    fs = fsspec.filesystem("memory")
    if fs.exists(MEMORY):
        fs.rm(MEMORY, recursive=True)


def _patterns(shards, scheme: str, split: str, n: int) -> str:
    """The brace pattern of a split's shards: a local path, a `pipe:cat` command, an http URL, or an fsspec URL
    (memory://: the split's folder copied there as it is now)."""
    names = f"{split}/{split}-{{000000..{n - 1:06d}}}.tar"
    root = shards["root"]
    if scheme == "memory":
        fs = fsspec.filesystem("memory")
        for file in (root / split).iterdir():
            fs.pipe(f"{MEMORY}/{split}/{file.name}", file.read_bytes())
    return {"local": f"{root}/{names}", "pipe": f"pipe:cat {root}/{names}", "http": f"{shards['http']}/{names}",
            "memory": f"{MEMORY}/{names}"}[scheme]


def _datamodule(shards, scheme: str, **kw) -> EgoPoseDataModule:
    train = SourceConfig("ego", [_patterns(shards, scheme, "train", 3)])
    val = SourceConfig("ego", [_patterns(shards, scheme, "val", 2)], augmentation="none")
    return EgoPoseDataModule(train_sources=[train], val_sources=[val], **{**SMALL, **kw})


def _assert_batches_equal(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want) and len(want) > 0
    for a, b in zip(got, want):
        assert a["key"] == b["key"]
        for name, value in b.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(a[name], value), name


@pytest.mark.parametrize("scheme", ["pipe", "http", "memory"])
def test_training_and_validation_over_urls_equal_local_reads(shards, scheme):
    def train_batches(dm):
        stream = iter(dm.train_dataset(rank=0))
        return [next(stream) for _ in range(6)]  # 18 samples: more than the 12 stored, shards drawn again

    local, remote = _datamodule(shards, "local"), _datamodule(shards, scheme)
    _assert_batches_equal(train_batches(remote), train_batches(local))
    assert remote.skipped == {"ego": 0}
    # validation in a DataLoader worker (the command runs there), every sample once, in order
    _assert_batches_equal(list(_datamodule(shards, scheme, num_workers=1).val_dataloader()),
                          list(local.val_dataloader()))


@pytest.mark.parametrize("scheme", ["pipe", "http", "memory"])
def test_data_check_over_urls_equals_local(shards, scheme, capsys):
    (shards["root"] / "train" / "index.json").write_text(json.dumps(
        {"shards": {"train-000000.tar": 4, "train-000001.tar": 4, "train-000002.tar": 5}}))
    outputs = []
    for s in ("local", scheme):
        assert data_main(["check", _patterns(shards, s, "train", 3), "--json"]) == 1  # the wrong count
        outputs.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    local, remote = outputs
    assert remote["samples"] == local["samples"] == 12 and remote["by_source"] == local["by_source"]
    # the index.json beside the shards was reached through the same scheme: the same count flagged
    [error] = remote["errors"]
    assert error["reason"] == "index.json says 5 samples, found 4" and error["key"] == "<index>"
    assert error["shard"] == expand_paths([_patterns(shards, scheme, "train", 3)])[2]
    # no index.json beside the shards (pipe: its command fails quietly, http: a 404): counts from the one pass
    val = expand_paths([_patterns(shards, scheme, "val", 2)])
    assert indexed_counts(val) == {url: None for url in val}
    assert index_location(val[0]) == val[0].replace("val-000000.tar", "index.json")
    assert check_shards(val, progress=False).errors == []


@pytest.mark.parametrize("scheme", ["pipe", "http"])
def test_a_failing_url_is_named(shards, scheme, capsys):
    missing = {"pipe": f"pipe:cat {shards['root']}/val/nope.tar", "http": f"{shards['http']}/val/nope.tar"}[scheme]
    status = {"pipe": missing.removeprefix("pipe:"), "http": "curl .*"}[scheme]
    failed = f"{missing}: sample '<start>': damaged tar: .*\\({status} exited with status"
    with pytest.raises(SampleError, match=failed):
        list(iter_raw_samples(missing))
    val = SourceConfig("ego", [_patterns(shards, scheme, "val", 2), missing], augmentation="none")
    with pytest.raises(SampleError) as raised:  # validation: an error naming the URL
        list(EgoPoseDataModule(val_sources=[val], **SMALL).val_dataloader())
    assert raised.value.shard == missing
    # a source of that URL alone: the damage (URL, exit status), not "no samples"
    with pytest.raises(InputError, match=f"source 'ego': no sample could be read from its 1 shard\\(s\\): {failed}"):
        EgoPoseDataModule(val_sources=[SourceConfig("ego", [missing])], **SMALL).val_dataloader()
    assert data_main(["check", missing]) == 1
    assert f"BAD {missing} <start>: damaged tar" in capsys.readouterr().out


def test_a_stream_that_ends_early_is_a_damaged_shard(shards, recwarn):
    """`head -c` cuts the stream inside a sample: validation stops naming the URL, training skips and counts it
    as it does a truncated local shard; a header declaring 2^50 bytes over a stream allocates nothing large."""
    root = shards["root"]
    cut = f"pipe:head -c 5000 {root}/train/train-000000.tar"
    with pytest.raises(SampleError, match=f"^{cut}: sample 'train00x0000': damaged tar: unexpected end of data$"):
        list(iter_raw_samples(cut))
    whole = f"{root}/train/train-00000{{1..2}}.tar"
    dm = EgoPoseDataModule(train_sources=[SourceConfig("ego", [cut, whole])], **SMALL)
    stream = iter(dm.train_dataset(rank=0))
    keys = [k for _ in range(8) for k in next(stream)["key"]]
    assert dm.skipped["ego"] > 0 and not any(k.startswith("train00x") for k in keys)
    assert any("damaged tar" in str(w.message) and cut in str(w.message) for w in recwarn)
    info = tarfile.TarInfo("huge.jpg")
    info.size = 2**50
    header = info.tobuf(tarfile.GNU_FORMAT)
    (root / "huge.tar").write_bytes(header + bytes(4096))
    with pytest.raises(SampleError, match="unexpected end of data"):
        list(iter_raw_samples(f"pipe:cat {root}/huge.tar"))


def test_url_patterns_expand_by_braces_only(tmp_path):
    urls = expand_paths(["pipe:aws s3 cp s3://bucket/xr/train-{000000..000002}.tar -", "https://h/x/*.tar"])
    assert urls == [f"pipe:aws s3 cp s3://bucket/xr/train-00000{i}.tar -" for i in range(3)] + ["https://h/x/*.tar"]
    assert index_location(urls[0]) == "pipe:aws s3 cp s3://bucket/xr/index.json -"
    with pytest.raises(FileNotFoundError, match="shard URL 'nosuch://h/x.tar': no reader for the scheme 'nosuch:'"):
        expand_paths(["nosuch://h/x.tar"])
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        info = tarfile.TarInfo("k.json")
        info.size = 2
        tar.addfile(info, io.BytesIO(b"{}"))
    (tmp_path / "one.tar").write_bytes(buf.getvalue())
    raw = list(iter_raw_samples(f"pipe:cat {tmp_path}/one.tar"))
    assert raw == [{"__key__": "k", "__url__": f"pipe:cat {tmp_path}/one.tar", "json": b"{}"}]


def test_the_index_lookup_never_runs_a_rewritten_command_with_shell_operators(shards, tmp_path):
    """`pipe:cat SRC/x.tar | tee CACHE/x.tar`: rewriting its last *.tar gave `... | tee CACHE/index.json`, which
    wrote the shard over the cache's index; such a command (or a URL naming two shards) has no index lookup, its
    samples are counted in one pass, and nothing is written."""
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "index.json").write_text('{"shards": {}}')
    teed = f"pipe:cat {shards['root']}/val/val-000000.tar | tee {cache}/val-000000.tar"
    assert index_location(teed) is None and indexed_counts([teed]) == {teed: None}
    assert (cache / "index.json").read_text() == '{"shards": {}}'
    assert check_shards([teed], progress=False).samples == 3  # counted in its pass
    plain = f"pipe:cat {shards['root']}/val/val-000000.tar"
    assert index_location(plain) == f"pipe:cat {shards['root']}/val/index.json"


@pytest.mark.parametrize("command", ["sleep 30; cat INDEX", "yes"], ids=["stalls", "endless"])
def test_an_index_command_that_stalls_or_never_ends_is_given_up(command, shards, monkeypatch):
    """The index fetch is bounded in time (INDEX_TIMEOUT) and bytes: a stalled command is killed, an endless one
    stops at the byte bound; either leaves no index (the samples are counted in one pass), instead of hanging
    or reading 1.8 GB into memory in 10 s."""
    from egopose_pl.data import shards as shard_io

    monkeypatch.setattr(shard_io, "INDEX_TIMEOUT", 1.0)
    index = shards["root"] / "val" / "index.json"
    start = time.monotonic()
    assert shard_io.read_index("pipe:" + command.replace("INDEX", str(index))) == {}
    assert time.monotonic() - start < 10


def test_a_stream_that_stalls_is_a_damaged_shard_naming_the_url(shards, monkeypatch):
    """A `pipe:` command (or an http server: curl is one) that stops sending mid-shard: after STREAM_TIMEOUT s
    without a byte the shard is damaged, named with its URL and the last key read, instead of a silent hang."""
    from egopose_pl.data import shards as shard_io

    monkeypatch.setattr(shard_io, "STREAM_TIMEOUT", 1.0)
    shard = shards["root"] / "val" / "val-000000.tar"
    stalled = f"pipe:head -c {shard.stat().st_size // 2} {shard}; sleep 60"
    with pytest.raises(SampleError, match=rf"{re.escape(stalled)}: sample '.*': damaged tar: no data for 1 s: "
                                          "a stalled stream"):
        list(iter_raw_samples(stalled))
    assert len(list(iter_raw_samples(f"pipe:cat {shard}"))) == 3  # a stream that keeps coming is read whole


def test_webdataset_command_schemes_are_read_timed_and_checked_like_pipes(shards, tmp_path, monkeypatch):
    """A scheme webdataset's gopen reads by a command (gs: through gsutil here, a fake one on PATH) is adopted as a
    shard command: read whole, a stall after STREAM_TIMEOUT s a damaged shard, a failing command named with its
    exit status."""
    from egopose_pl.data import shards as shard_io

    shard = shards["root"] / "val" / "val-000000.tar"
    fake = tmp_path / "bin" / "gsutil"
    fake.parent.mkdir()
    fake.write_text(f'#!/bin/sh\ncase "$2" in\n  gs://b/good.tar) exec cat {shard} ;;\n'
                    f'  gs://b/stall.tar) head -c {shard.stat().st_size // 2} {shard}; exec sleep 60 ;;\n'
                    '  *) exit 3 ;;\nesac\n')
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}:{__import__('os').environ['PATH']}")
    monkeypatch.setattr(shard_io, "STREAM_TIMEOUT", 1.0)
    assert len(list(iter_raw_samples("gs://b/good.tar"))) == 3
    with pytest.raises(SampleError, match=r"gs://b/stall.tar: sample '.*': damaged tar: no data for 1 s"):
        list(iter_raw_samples("gs://b/stall.tar"))
    with pytest.raises(SampleError, match=r"damaged tar: .*\(gsutil cat gs://b/gone.tar exited with status 3\)$"):
        list(iter_raw_samples("gs://b/gone.tar"))


class _StallingHandler(http.server.BaseHTTPRequestHandler):
    """Answers every GET with the start of a body, then sends nothing more for 30 s."""

    def do_GET(self):
        self.send_response(200)
        self.send_header("Content-Length", "1000")
        self.end_headers()
        self.wfile.write(b'{"shards": ')
        self.wfile.flush()
        time.sleep(30)

    def log_message(self, *args):
        pass


def test_fewer_url_evaluation_shards_than_readers_is_refused_with_the_fix(shards):
    """2 val shards over http read by 4 workers: each would download both; refused, naming the counts and the fix
    (local shards only warn: reading a local file twice costs no download)."""
    for scheme, workers in (("http", 4), ("pipe", 3)):
        dm = _datamodule(shards, scheme, num_workers=workers)
        with pytest.raises(InputError, match=f"2 evaluation shards \\(2 of them URLs\\) over 1 rank\\(s\\) x {workers} "
                           f"worker\\(s\\) = {workers} readers: every reader would download every shard; write the "
                           f"set as a multiple of {workers} shards, or give --data.num_workers 2 \\(or fewer\\)"):
            dm.val_dataloader()
    with pytest.warns(UserWarning, match="fewer shards than readers"):
        _datamodule(shards, "local", num_workers=4).val_dataloader()
    _datamodule(shards, "http", num_workers=2).val_dataloader()  # 2 readers, 2 shards: fine


class _UnavailableHandler(http.server.BaseHTTPRequestHandler):
    requests = 0

    def do_GET(self):
        type(self).requests += 1
        self.send_error(503)

    def log_message(self, *args):
        pass


def test_an_unavailable_http_server_is_named_after_a_few_retries(capsys):
    """A 503 on every request: curl retries HTTP_RETRIES times, 2 s apart (webdataset's own command: 30 times, a
    minute), then the shard is damaged, naming the URL and curl's status, and curl's reason is on stderr."""
    from egopose_pl.data.shards import HTTP_RETRIES

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _UnavailableHandler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/train/train-000000.tar"
    try:
        start = time.monotonic()
        with pytest.raises(SampleError, match=f"{url}: sample '<start>': damaged tar: .*curl .* exited with status 22"):
            list(iter_raw_samples(url))
        assert time.monotonic() - start < 2 * HTTP_RETRIES + 10
        assert _UnavailableHandler.requests == 1 + HTTP_RETRIES
    finally:
        server.shutdown()
        server.server_close()


def test_an_http_index_that_stalls_is_given_up(monkeypatch):
    """An http server that stops sending the index.json beside a shard: after INDEX_TIMEOUT s without a byte the
    lookup gives up (no index: the samples are counted in one pass) instead of hanging."""
    from egopose_pl.data import shards as shard_io

    monkeypatch.setattr(shard_io, "INDEX_TIMEOUT", 1.0)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _StallingHandler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        start = time.monotonic()
        assert shard_io.read_index(f"http://127.0.0.1:{server.server_address[1]}/set/index.json") == {}
        assert time.monotonic() - start < 10
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("reader", ["plain", "ignores SIGTERM"])
def test_a_shard_command_ends_with_the_process_reading_it(reader, tmp_path):
    """A process reading a `pipe:` shard is SIGKILLed while the command (a shell pipeline whose parts wait) sends
    nothing: the command's whole process group ends within seconds (the kernel's parent-death signal to its shell,
    whose trap ends the group), also when the reader ignores SIGTERM as DataLoader workers do. Before, the shell and
    its children lived on, orphaned."""
    group_file = tmp_path / "group"
    ignore = "signal.signal(signal.SIGTERM, signal.SIG_IGN)" if reader != "plain" else ""
    script = (f"import signal\n{ignore}\nfrom egopose_pl.data.shards import iter_raw_samples\n"
              f"list(iter_raw_samples('pipe:echo $$ > {group_file}; sleep 120 | cat'))\n")
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 30
        while not (group_file.exists() and group_file.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.1)
        group = int(group_file.read_text())
        assert len(live_members(group=group)) >= 3  # the shell, sleep, cat
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 10
        while live_members(group=group) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert live_members(group=group) == []
    finally:
        proc.kill()
        proc.wait()


def test_fsspec_urls_expand_by_glob_and_name_a_missing_backend(shards):
    """An fsspec URL (s3://, az://, gcs://, ...; memory:// here) expands by glob as a local path does (fsspec lists
    the folder); a glob matching nothing is an error naming it; a protocol whose backend package is not installed
    (s3fs for s3://, not installed here) is a damaged shard naming the package, not a traceback."""
    _patterns(shards, "memory", "train", 3)
    assert expand_paths([f"{MEMORY}/train/train-*.tar"]) == [f"{MEMORY}/train/train-00000{i}.tar" for i in range(3)]
    with pytest.raises(FileNotFoundError, match=f"no shards match '{MEMORY}/train/nope-\\*.tar'"):
        expand_paths([f"{MEMORY}/train/nope-*.tar"])
    s3 = "s3://bucket/xr/train-000000.tar"
    assert expand_paths([s3]) == [s3] and index_location(s3) == "s3://bucket/xr/index.json"
    with pytest.raises(SampleError, match=f"^{s3}: sample '<start>': damaged tar: .*s3fs"):
        list(iter_raw_samples(s3))
